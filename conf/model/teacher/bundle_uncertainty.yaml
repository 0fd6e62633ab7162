# The geometry-conditioned teacher of the full model (Table 6's last row): G = (D, V, R, C) of the pose at the
# coarse feature map's resolution, the distillation masked by V times the matching's certainty. Training only:
# the teacher term trains it on the GT pose's G; after warmup_steps the distill term feeds the estimated
# pose's G back into the student's latent (and, with coupling: full, into the pose). dmm_align/models/teacher.py.
_target_: dmm_align.models.teacher.BundleUncertaintyTeacher
feature_dim: ${scale.feature_dim_c}
schedule:
  _target_: dmm_align.models.diffusion.CosineSchedule
  steps: 1000
# z: the coarse image features projected to latent_dim channels, normalized over the pixels
latent_dim: 8
width: 32
num_blocks: 3
# optimizer steps before the distillation term is on (a random teacher's gradient is noise)
warmup_steps: 500
# the distillation's timesteps (the extremes carry little signal)
t_min: 20
t_max: 980
# G's scales: depth in units of depth_scale metres, residual as log(1 + r / residual_scale px); the dense
# depth's soft z-test (tau, metres) and normalized-convolution blur (sigma_px, latent pixels)
depth_scale: 4.0
residual_scale: ${protocol.ransac_px}
tau: 0.1
sigma_px: 1.0
