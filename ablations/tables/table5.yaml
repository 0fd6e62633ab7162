# Table 5 of the paper (\label{tab:hinge_main}), numbers copied from /work/shared/paper/dmm-align.tex.
# `dmm-align tables <sweep dir> --table 5` renders it from the runs; ablations/README.md explains.
table: 5
label: "tab:hinge_main"
title: "Effect of the differentiable geometric hinge on 7-Scenes"
caption: "Effect of the differentiable geometric hinge on 7-Scenes. Residual correction and uncertainty-aware weighting consistently improve performance."
# the header of the first column, as in the paper
row_header: "Hinge variant"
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
  - name: "Without hinge"
    ablation: t5_without_hinge
    paper: {IR: 53.2, FMR: 92.1, RR: 83.8}
  - name: "+ 3D offset only"
    ablation: t5_offset3d
    paper: {IR: 53.7, FMR: 92.2, RR: 84.7}
  - name: "+ 3D offset + 2D offset"
    ablation: t5_offset3d_2d
    paper: {IR: 54.1, FMR: 92.4, RR: 85.5}
  - name: "+ 3D offset + 2D offset + uncertainty weighting"
    ablation: full
    paper: {IR: 54.5, FMR: 92.5, RR: 86.2}
