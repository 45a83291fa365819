"""The paper's detectors and reduced-width members that train on a CPU (needs torch).

All are torchvision Faster R-CNN models with random initialisation (no weights can be
downloaded here) and real BatchNorm (torchvision's FrozenBatchNorm does nothing at
random init). The input is a 3-channel image: RGB, or the projected lidar image.

==================  ===========================================  ======================
arch                backbone + FPN                                purpose
==================  ===========================================  ======================
resnet50-fpn        ResNet-50, FPN 256 (torchvision)              the paper's big model
fbnet-fpn           FBNet-C (timm ``fbnetc_100``), FPN 128        the paper's small model
resnet18-fpn-lite   ResNet-18, FPN 128, 300 proposals             big family, CPU-trainable
fbnet-fpn-lite      FBNet-C x0.5, FPN 64, 100 proposals, light    small family, CPU-trainable
resnet18-fpn-narrow ResNet-18 at 3/8 width (timm), FPN 64, 300    big family, 30 MB demo buffet
resnet18-fpn-slim   ResNet-18 at 1/4 width (timm), FPN 48, 300    small family, demo buffet
==================  ===========================================  ======================

``resnet18-fpn-slim`` is the demo buffet's small model: from random initialisation on a CPU
it learned about three times faster than ``fbnet-fpn-lite`` (frame AP@0.5 0.42 against
0.14 after 960 iterations for the narrow ResNet and the FBNet on the same RGB frames), with
about half the narrow ResNet's parameters (1.13 M against 2.18 M; the FBNet has 1.41 M).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torchvision.models.detection import FasterRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import resnet_fpn_backbone
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.ops import FeaturePyramidNetwork, MultiScaleRoIAlign
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

from edge_buffet.core.errors import InputError, suggest


@dataclass(frozen=True)
class ArchConfig:
    family: str  # "resnet" (torchvision backbone) | "fbnet" | "timm" (timm backbone)
    backbone: str
    fpn_channels: int
    proposals_test: int
    proposals_train: int
    box_head: int
    width: float = 1.0
    #: extra arguments for a timm backbone (e.g. narrower ResNet channels)
    timm_args: tuple[tuple[str, Any], ...] = ()


ARCHS: dict[str, ArchConfig] = {
    "resnet50-fpn": ArchConfig("resnet", "resnet50", 256, 1000, 2000, 1024),
    "fbnet-fpn": ArchConfig("fbnet", "fbnetc_100", 128, 1000, 2000, 1024),
    "resnet18-fpn-lite": ArchConfig("resnet", "resnet18", 128, 300, 600, 256),
    "fbnet-fpn-lite": ArchConfig("fbnet", "fbnetc_100", 64, 100, 300, 128, width=0.5),
    # the demo buffet's big model: a ResNet-18 at 3/8 width keeps four detectors in 30 MB
    "resnet18-fpn-narrow": ArchConfig(
        "timm",
        "resnet18",
        64,
        300,
        600,
        128,
        timm_args=(("channels", (24, 48, 96, 192)), ("stem_width", 24)),
    ),
    # the demo buffet's small model: the same ResNet-18 at 1/4 width
    "resnet18-fpn-slim": ArchConfig(
        "timm",
        "resnet18",
        48,
        300,
        600,
        128,
        timm_args=(("channels", (16, 32, 64, 128)), ("stem_width", 16)),
    ),
}


class TimmFpnBackbone(nn.Module):
    """A timm feature extractor (strides 8, 16, 32) with an FPN and a max-pool level."""

    def __init__(self, name: str, width: float, out_channels: int, **timm_args: Any) -> None:
        super().__init__()
        body: Any
        if width == 1.0:
            import timm

            body = timm.create_model(
                name, pretrained=False, features_only=True, out_indices=(2, 3, 4), **timm_args
            )
        else:  # timm's create_model rejects channel_multiplier for fbnetc; the generator takes it
            from timm.models.efficientnet import _gen_fbnetc

            body = _gen_fbnetc(
                name, width, pretrained=False, features_only=True, out_indices=(2, 3, 4)
            )
        self.body = body
        self.fpn = FeaturePyramidNetwork(
            list(body.feature_info.channels()), out_channels, LastLevelMaxPool()
        )
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        feats = self.body(x)
        return self.fpn(OrderedDict((str(i), f) for i, f in enumerate(feats)))


def build_detector(
    arch: str,
    num_classes: int,
    image_size: tuple[int, int] = (288, 480),
    score_threshold: float = 0.05,
    detections_per_img: int = 100,
    roi_samples: int = 512,
    input_scale: float = 1.0,
) -> FasterRCNN:
    """A random-init Faster R-CNN of ``arch`` for ``num_classes`` classes (+ background).

    ``image_size`` (H, W) is the size the model runs at: torchvision's transform is set
    so that frames of that size are not rescaled (its default upscales to 800 px).
    ``roi_samples`` is the proposals per image sampled for the box head's loss (training
    only; torchvision's default 512). ``input_scale`` < 1 makes a reduced-resolution
    detector: the model resizes each frame by that factor before its backbone (the resize
    is part of the model, and of its ONNX graph) and returns boxes in input pixels.
    """
    _check_build(arch, num_classes, input_scale)
    cfg = ARCHS[arch]
    backbone, names = _backbone(cfg)
    # strides 8, 16, 32 and the pool level; anchors from 16 px for small, far objects
    anchors = AnchorGenerator(
        sizes=((16,), (32,), (64,), (128,)), aspect_ratios=((0.5, 1.0, 2.0),) * 4
    )
    roi = MultiScaleRoIAlign(featmap_names=names, output_size=7, sampling_ratio=2)
    head = TwoMLPHead(cfg.fpn_channels * 7 * 7, cfg.box_head)
    h, w = image_size
    model = FasterRCNN(
        backbone,
        num_classes=None,
        box_predictor=FastRCNNPredictor(cfg.box_head, num_classes + 1),
        min_size=round(min(h, w) * input_scale),
        max_size=round(max(h, w) * input_scale),
        image_mean=[0.0, 0.0, 0.0],
        image_std=[1.0, 1.0, 1.0],
        rpn_anchor_generator=anchors,
        box_roi_pool=roi,
        box_head=head,
        rpn_pre_nms_top_n_test=cfg.proposals_test,
        rpn_post_nms_top_n_test=cfg.proposals_test,
        rpn_pre_nms_top_n_train=cfg.proposals_train,
        rpn_post_nms_top_n_train=cfg.proposals_train,
        box_score_thresh=score_threshold,
        box_detections_per_img=detections_per_img,
        box_batch_size_per_image=roi_samples,
    )
    return model


def _check_build(arch: str, num_classes: int, input_scale: float) -> None:
    """Refuse an input scale outside [0.1, 1], an unknown architecture or no classes."""
    if not 0.1 <= input_scale <= 1.0:
        raise InputError(f"input scale must lie in [0.1, 1], got {input_scale}")
    if arch not in ARCHS:
        raise InputError(
            f"unknown detector architecture {arch!r}{suggest(arch, ARCHS)}; use {', '.join(ARCHS)}"
        )
    if num_classes < 1:
        raise InputError(f"num_classes must be >= 1, got {num_classes}")


def _backbone(cfg: ArchConfig) -> tuple[Any, list[str]]:
    """The backbone with its FPN, and the names of the feature maps the box head pools."""
    backbone: Any
    if cfg.family == "resnet":
        backbone = _resnet_backbone(cfg)
    else:
        backbone = TimmFpnBackbone(cfg.backbone, cfg.width, cfg.fpn_channels, **dict(cfg.timm_args))
    return backbone, ["0", "1", "2"]


def _resnet_backbone(cfg: ArchConfig) -> Any:
    """A torchvision ResNet with an FPN of ``cfg.fpn_channels`` and a max-pool level."""
    backbone = resnet_fpn_backbone(
        backbone_name=cfg.backbone,
        weights=None,
        norm_layer=nn.BatchNorm2d,
        trainable_layers=5,
        returned_layers=[2, 3, 4],
        extra_blocks=LastLevelMaxPool(),
    )
    # resnet_fpn_backbone fixes 256 FPN channels; rebuild the FPN at the configured width
    if cfg.fpn_channels != 256:
        in_list = [blk[0].in_channels for blk in backbone.fpn.inner_blocks]
        backbone.fpn = FeaturePyramidNetwork(in_list, cfg.fpn_channels, LastLevelMaxPool())
        backbone.out_channels = cfg.fpn_channels
    return backbone


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
