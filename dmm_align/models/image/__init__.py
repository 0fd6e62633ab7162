"""Image encoders."""

from dmm_align.models.features import ImageFeatures
from dmm_align.models.image.resnet_fpn import BasicBlock, ConvNormAct, ResNetFPN

__all__ = ["BasicBlock", "ConvNormAct", "ImageFeatures", "ResNetFPN"]
