# Table 3's "coexistence without coupling": the refinement reads the initial pose's state in every round,
# the teacher a detached pose (no teacher gradient reaches the pose).
_target_: dmm_align.models.loop.Uncoupled
