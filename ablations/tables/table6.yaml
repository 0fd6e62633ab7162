# Table 6 of the paper (\label{tab:distill_main}), numbers copied from /work/shared/paper/dmm-align.tex.
# `dmm-align tables <sweep dir> --table 6` renders it from the runs; ablations/README.md explains.
table: 6
label: "tab:distill_main"
title: "Effect of geometry-conditioned distillation on 7-Scenes"
caption: "Effect of geometry-conditioned distillation on 7-Scenes. Richer geometric cues and uncertainty-aware masking consistently improve performance."
# the header of the first column, as in the paper
row_header: "Distillation variant"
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
  - name: "Depth only + binary mask"
    ablation: t6_depth_binary
    paper: {IR: 52.5, FMR: 92.0, RR: 82.4}
  - name: "Depth + reprojection + soft mask"
    ablation: t6_depth_reproj_soft
    paper: {IR: 53.3, FMR: 92.2, RR: 83.9}
  - name: "Full geometry bundle + soft mask"
    ablation: t6_bundle_soft
    paper: {IR: 54.0, FMR: 92.4, RR: 85.2}
  - name: "Full geometry bundle + uncertainty-aware soft mask"
    ablation: full
    paper: {IR: 54.5, FMR: 92.5, RR: 86.2}
