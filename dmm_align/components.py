"""Imports every module that registers a component, so the registry is complete."""

import dmm_align.data.datasets  # noqa: F401
import dmm_align.data.rgbdv2  # noqa: F401
import dmm_align.data.sevenscenes_official  # noqa: F401
import dmm_align.models.diffusion  # noqa: F401
import dmm_align.models.hinge  # noqa: F401
import dmm_align.models.identity  # noqa: F401
import dmm_align.models.image.resnet_fpn  # noqa: F401
import dmm_align.models.loop  # noqa: F401
import dmm_align.models.matching.coarse  # noqa: F401
import dmm_align.models.matching.extraction  # noqa: F401
import dmm_align.models.matching.fine  # noqa: F401
import dmm_align.models.matching.formulations  # noqa: F401
import dmm_align.models.oracle  # noqa: F401
import dmm_align.models.point.kpconv_fpn  # noqa: F401
import dmm_align.models.pose_solvers  # noqa: F401
import dmm_align.models.teacher  # noqa: F401
