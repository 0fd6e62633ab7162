# Table 1 of the paper (\label{tab:1}), numbers copied from /work/shared/paper/dmm-align.tex.
# `dmm-align tables <sweep dir> --table 1` renders it from the runs; ablations/README.md explains.
table: 1
label: "tab:1"
title: "Registration results of DMM-Align and baselines on 7-Scenes"
caption: "Registration results of DMM-Align and baselines on 7-Scenes. The best result for each metric is shown in bold."
# the header of the first column, as in the paper
row_header: "Model"
# data.name of the paper's runs (runs on another dataset are shown under their own dataset)
datasets: [7scenes]
# 7-Scenes: the scene of each run's per_scene key (a '7scenes-' prefix is dropped), the paper's column label
scenes:
  - {key: chess, label: Chess}
  - {key: fire, label: Fire}
  - {key: heads, label: Heads}
  - {key: office, label: Office}
  - {key: pumpkin, label: Pump}
  - {key: redkitchen, label: Kitchen}
  - {key: stairs, label: Stairs}
# scenes: one block per metric, a column per scene and the mean; metrics: a column per metric (mean over scenes)
layout: scenes
metrics: [IR, FMR, RR]
# rows of other published methods are quoted (their paper numbers only, no runs)
rows:
  - name: "FCGF"
    ablation: null
    quoted: true
    paper:
      IR: {chess: 34.2, fire: 32.8, heads: 14.8, office: 26.0, pumpkin: 23.3, redkitchen: 22.5, stairs: 6.0, mean: 22.8}
      FMR: {chess: 99.7, fire: 98.2, heads: 69.9, office: 97.1, pumpkin: 83.0, redkitchen: 87.7, stairs: 16.2, mean: 78.8}
      RR: {chess: 89.5, fire: 79.7, heads: 19.2, office: 85.9, pumpkin: 69.4, redkitchen: 79.0, stairs: 6.8, mean: 61.4}
  - name: "P2Net"
    ablation: null
    quoted: true
    paper:
      IR: {chess: 55.2, fire: 46.7, heads: 13.0, office: 36.2, pumpkin: 32.0, redkitchen: 32.8, stairs: 5.8, mean: 31.7}
      FMR: {chess: 100.0, fire: 99.3, heads: 58.9, office: 99.1, pumpkin: 87.2, redkitchen: 92.2, stairs: 16.2, mean: 79.0}
      RR: {chess: 96.9, fire: 86.5, heads: 20.5, office: 91.7, pumpkin: 75.3, redkitchen: 85.2, stairs: 4.1, mean: 65.7}
  - name: "Predator"
    ablation: null
    quoted: true
    paper:
      IR: {chess: 34.7, fire: 33.8, heads: 16.6, office: 25.9, pumpkin: 23.1, redkitchen: 22.2, stairs: 7.5, mean: 23.4}
      FMR: {chess: 91.3, fire: 95.1, heads: 76.7, office: 88.6, pumpkin: 79.2, redkitchen: 80.6, stairs: 31.1, mean: 77.5}
      RR: {chess: 69.6, fire: 60.7, heads: 17.8, office: 62.9, pumpkin: 56.2, redkitchen: 62.6, stairs: 9.5, mean: 48.5}
  - name: "2D3D-MATR"
    ablation: matr
    quoted: false
    paper:
      IR: {chess: 72.1, fire: 66.0, heads: 31.3, office: 60.7, pumpkin: 50.2, redkitchen: 52.5, stairs: 18.1, mean: 50.1}
      FMR: {chess: 100.0, fire: 99.6, heads: 98.6, office: 100.0, pumpkin: 92.4, redkitchen: 95.9, stairs: 58.1, mean: 92.1}
      RR: {chess: 96.9, fire: 90.7, heads: 52.1, office: 95.5, pumpkin: 80.9, redkitchen: 86.1, stairs: 28.4, mean: 75.8}
  - name: "Diff2I2P"
    latex: "Diff$^2$I2P"
    ablation: null
    quoted: true
    paper:
      IR: {chess: 74.1, fire: 68.8, heads: 39.2, office: 65.6, pumpkin: 52.1, redkitchen: 54.2, stairs: 18.1, mean: 53.2}
      FMR: {chess: 100.0, fire: 100.0, heads: 100.0, office: 100.0, pumpkin: 93.4, redkitchen: 96.2, stairs: 55.4, mean: 92.2}
      RR: {chess: 99.0, fire: 95.6, heads: 74.0, office: 98.9, pumpkin: 86.8, redkitchen: 90.2, stairs: 36.5, mean: 83.0}
  - name: "DMM-Align"
    ablation: full
    quoted: false
    paper:
      IR: {chess: 76.2, fire: 69.3, heads: 42.9, office: 66.7, pumpkin: 52.1, redkitchen: 55.6, stairs: 18.9, mean: 54.5}
      FMR: {chess: 100.0, fire: 100.0, heads: 99.9, office: 100.0, pumpkin: 93.7, redkitchen: 96.9, stairs: 57.1, mean: 92.5}
      RR: {chess: 98.9, fire: 96.8, heads: 80.6, office: 99.3, pumpkin: 87.1, redkitchen: 94.6, stairs: 45.9, mean: 86.2}
