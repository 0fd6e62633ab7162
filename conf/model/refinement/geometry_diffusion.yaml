# Geometry-aware matching-matrix diffusion (paper Sec. 3.3): each pixel's local row (its k candidates + the
# dustbin) is denoised under the geometric cues of the current loop round's pose; one DDIM step per loop
# round (model.loop.iterations rounds). dmm_align/models/diffusion.py says what each switch does.
_target_: dmm_align.models.diffusion.GeometryDiffusion
schedule:
  _target_: dmm_align.models.diffusion.CosineSchedule
  steps: 1000
# x0 in training: GroundTruthTarget (the GT local assignment) or InitialTarget (the feature-based E)
target:
  _target_: dmm_align.models.diffusion.GroundTruthTarget
# X0Prediction (NLL against the target, as Diff-Reg; focal with +model.refinement.parameterization.focal_gamma=G)
# or EpsPrediction (noise MSE)
parameterization:
  _target_: dmm_align.models.diffusion.X0Prediction
cues:
  _target_: dmm_align.models.diffusion.GeometricCues
  reprojection: true
  depth_order: true
  visibility: true
  support: true
  residual_scale_px: ${protocol.ransac_px}
  depth_scale_m: 0.1
  # neighbours: other pixels of the patch within this distance (original-image pixels); they support a
  # candidate when their own best point lies within support_radius_m of it
  support_radius_px: 6.0
  support_radius_m: ${scale.voxel_size}
denoiser_dim: 32
denoiser_layers: 2
denoiser_heads: 2
# DDIM steps at inference, one per loop round; inference starts from the initial E noised to start_step
# (SDEdit), or from pure noise at T with from_noise
num_steps: ${model.loop.iterations}
start_step: 300
from_noise: false
temperature: 0.5
seed: ${seed}
