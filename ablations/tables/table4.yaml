# Table 4 of the paper (\label{tab:matrix_main}), numbers copied from /work/shared/paper/dmm-align.tex.
# `dmm-align tables <sweep dir> --table 4` renders it from the runs; ablations/README.md explains.
table: 4
label: "tab:matrix_main"
title: "Effect of matching matrix modeling on 7-Scenes"
caption: "Effect of matching matrix modeling on 7-Scenes. More flexible correspondence modeling and geometry-aware diffusion consistently improve performance."
# the header of the first column, as in the paper
row_header: "Matching formulation"
# data.name of the paper's runs (runs on another dataset are shown under their own dataset)
datasets: [7scenes]
# 7-Scenes: the scene of each run's per_scene key (a '7scenes-' prefix is dropped), the paper's column label.
# The paper reports the mean only; runs with several scenes also get a per-scene block.
scenes:
  - {key: chess, label: Chess}
  - {key: fire, label: Fire}
  - {key: heads, label: Heads}
  - {key: office, label: Office}
  - {key: pumpkin, label: Pump}
  - {key: redkitchen, label: Kitchen}
  - {key: stairs, label: Stairs}
# scenes: one block per metric, a column per scene and the mean; metrics: a column per metric (mean over scenes)
layout: metrics
metrics: [IR, FMR, RR]
# each row is the full model with one axis changed (ablations/README.md); the last row is the full model
rows:
  - name: "Strict doubly stochastic"
    ablation: t4_strict_ds
    paper: {IR: 52.6, FMR: 92.0, RR: 82.4}
  - name: "Partial doubly stochastic"
    ablation: t4_partial_ds
    paper: {IR: 53.1, FMR: 92.1, RR: 83.6}
  - name: "Partial DS + dustbin"
    ablation: t4_partial_ds_dustbin
    paper: {IR: 53.8, FMR: 92.3, RR: 84.7}
  - name: "Partial DS + dustbin + geometry-aware diffusion"
    ablation: full
    paper: {IR: 54.5, FMR: 92.5, RR: 86.2}
