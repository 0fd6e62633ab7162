# Table 3 of the paper (\label{tab:closedloop_main}), numbers copied from /work/shared/paper/dmm-align.tex.
# `dmm-align tables <sweep dir> --table 3` renders it from the runs; ablations/README.md explains.
table: 3
label: "tab:closedloop_main"
title: "Overall effect of DMM-Align on 7-Scenes"
caption: "Overall effect of DMM-Align on 7-Scenes. DMM-Align consistently outperforms reduced variants, showing the benefit of explicit closed-loop coupling."
# the header of the first column, as in the paper
row_header: "Model"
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
  - name: "Matrix diffusion only"
    ablation: t3_diffusion_only
    paper: {IR: 52.7, FMR: 92.1, RR: 81.6}
  - name: "Distillation only"
    ablation: t3_distillation_only
    paper: {IR: 53.3, FMR: 92.3, RR: 83.3}
  - name: "Coexistence without coupling"
    ablation: t3_coexistence
    paper: {IR: 53.9, FMR: 92.4, RR: 84.7}
  - name: "DMM-Align (full)"
    ablation: full
    paper: {IR: 54.5, FMR: 92.5, RR: 86.2}
