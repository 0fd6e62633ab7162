# The geometric state of a pose: z-buffer of the projected cloud, per candidate its reprojection residual,
# front gap and visibility, per pixel its confidence.
_target_: dmm_align.models.loop.ZBufferGeometry
# a point within this depth (metres) of the z-buffer at its projection lies on the front surface
front_tolerance: 0.05
