# Table 2 of the paper (\label{tab:2}), numbers copied from /work/shared/paper/dmm-align.tex.
# `dmm-align tables <sweep dir> --table 2` renders it from the runs; ablations/README.md explains.
table: 2
label: "tab:2"
title: "Registration results of DMM-Align and baselines on RGB-D Scenes V2"
caption: "Registration results of DMM-Align and baselines on RGB-D Scenes V2. The best result for each metric is shown in bold."
# the header of the first column, as in the paper
row_header: "Method"
# data.name of the paper's runs (runs on another dataset are shown under their own dataset)
datasets: [rgbdv2]
# the paper reports the mean over the test scenes only; the scenes are those of the runs
scenes: null
# scenes: one block per metric, a column per scene and the mean; metrics: a column per metric (mean over scenes)
layout: metrics
metrics: [PIR, IR, FMR, RR]
rows:
  - name: "FCGF"
    ablation: null
    quoted: true
    paper: {PIR: 20.1, IR: 10.3, FMR: 29.2, RR: 32.5}
  - name: "P2-Net"
    ablation: null
    quoted: true
    paper: {PIR: 30.4, IR: 14.5, FMR: 63.7, RR: 41.7}
  - name: "Predator"
    ablation: null
    quoted: true
    paper: {PIR: 32.6, IR: 15.8, FMR: 68.1, RR: 33.6}
  - name: "2D3D-MATR"
    ablation: matr
    quoted: false
    paper: {PIR: 57.6, IR: 36.3, FMR: 76.0, RR: 56.9}
  - name: "Diff2I2P"
    latex: "Diff$^2$I2P"
    ablation: null
    quoted: true
    paper: {PIR: 60.8, IR: 36.9, FMR: 77.1, RR: 60.5}
  - name: "DMM-Align"
    ablation: full
    quoted: false
    paper: {PIR: 62.4, IR: 39.8, FMR: 78.4, RR: 63.7}
