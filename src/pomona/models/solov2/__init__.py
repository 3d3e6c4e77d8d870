"""SOLOv2 and the segmentation paper's improved SOLOv2 (EfficientNetV2 + lightweight spatial attention).

Parts (each built from the previous one's ``output_shape()``, so no channel or stride is written twice):

* backbone (:mod:`pomona.models.backbones`): ``c2..c5`` with channels and strides;
* :class:`~.neck.FPNNeck`: torchvision's ``FeaturePyramidNetwork`` + max-pool P6 -> ``p2..p6``;
* :class:`~.neck.MaskFeatureBranch`: P2..P5 -> unified mask features at 1/4 scale (E channels);
* :class:`~.head.SOLOv2Head`: P2 halved, P6 brought to P5 (strides ``[8, 8, 16, 32, 32]``), each level
  resized to S x S (``[40, 36, 24, 16, 12]``), kernel tower (+2 coordinate channels) -> E-long 1x1
  kernels, category tower -> C sigmoid logits;
* :mod:`.targets`: scale ranges ``((1,96),(48,192),(96,384),(192,768),(384,2048))`` on sqrt(box area),
  centre region = centre of mass +- 0.2 x half box, capped to the centre cell +- 1;
* :mod:`.losses`: Dice x 3 over positives + sigmoid focal (2.0, 0.25) / (positives + 1);
* :mod:`.postprocess`: point NMS, score 0.1, top 500, masks > 0.5 larger than the level stride,
  maskness rescoring, Matrix NMS (gaussian, sigma 2), 0.05, top 100, paste back, boxes from masks;
* :class:`~.model.SOLOv2`: torchvision's ``GeneralizedRCNNTransform`` (normalise with the
  backbone's mean/std, resize 800/1333 by default, pad to 32) around :class:`~.model.SOLOv2Network`,
  the traceable part that :mod:`pomona.models.export` writes to ONNX.

Att-Blocks (``attention="none" | "mask_feature" | "kernel" | "both"``) replace the 3x3 convs of the
mask-feature branch (depthwise separable) and of the kernel tower (regular); see
:mod:`pomona.models.attention` for how the paper's K and channels are read.

Named builders (registered on import): ``solov2_r50``, ``solov2_effv2s``, ``solov2_effv2s_att`` (the
paper's model), ``solov2_effv2s_att_mask``, ``solov2_effv2s_att_kernel``, CPU variants
``solov2_r18_lite`` and ``solov2_mbv3_att``, and ``solov2_tiny`` for tests.

pomona's edge SOLOv2 for CPUs (:mod:`.edge`: a narrow BatchNorm FPN on C3..C5, one head shared by
P3 + P4 on their native grids, mask features by pixel shuffle, nothing resampled or group-normed):
``solov2_edge_p34_slim`` (the default edge design: a 64-channel head and a 1x1 last mask conv, 8.07
GFLOP at 640x480), ``solov2_edge_p34`` (a 96-channel head and a 3x3 last mask conv, 10.44 GFLOP),
``solov2_edge_p34_att`` (Att-Blocks) and ``solov2_edge_p345`` (a third level, P5).
"""

from pomona.models.solov2 import builders  # noqa: F401  (registers the named builders)
from pomona.models.solov2.model import SOLOv2, SOLOv2Network, build_solov2
from pomona.models.solov2.postprocess import PostprocessConfig

__all__ = ["SOLOv2", "SOLOv2Network", "build_solov2", "PostprocessConfig"]
