# Every stage coupled through the shared geometric state: each refinement round reads the previous round's
# state, the teacher the final pose as it is (its signal reaches the pose).
_target_: dmm_align.models.loop.FullCoupling
