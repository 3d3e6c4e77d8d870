"""YOLACT (Bolya et al. 2019), the segmentation paper's fastest comparison row (Table 2).

Parts (each sized from the previous one's ``output_shape()``):

* backbone (:mod:`pomona.models.backbones`): ResNet-50 ``c2..c5``, of which C3-C5 are used;
* :class:`~.network.YOLACTNeck`: torchvision's ``FeaturePyramidNetwork`` on C3-C5 plus
  ``LastLevelP6P7`` from C5 -> ``p3..p7`` (strides 8..128, 256 channels);
* :class:`~.network.YOLACTHead`: one head shared by all levels, a 3x3 conv + ReLU then, per anchor
  (3 per location: aspect ratios 1, 1/2, 2; size 3 x stride), ``C + 1`` softmax logits, 4 box
  deltas (torchvision ``BoxCoder``, weights 10, 10, 5, 5) and 32 tanh mask coefficients;
* :class:`~.network.ProtoNet`: 3 x (3x3 conv, ReLU) on P3, 2x bilinear up, 3x3 conv, ReLU, 1x1 conv
  to 32 prototypes, ReLU (stride 4);
* a 1x1 semantic-segmentation conv on P3 (auxiliary loss, training only);
* :mod:`.losses`: OHEM 3:1 softmax cross-entropy, smooth L1 x 1.5, box-cropped mask BCE x 6.125,
  semantic BCE x 1;
* :mod:`.postprocess`: score 0.05, Fast NMS (:func:`pomona.ops.fast_nms.fast_nms`, IoU 0.5, top 200
  per class), 100 per image, masks assembled, pasted back and cropped by their box.

Named builders (registered on import): ``yolact_r50_fpn`` and ``yolact_tiny`` (tests).
"""

from pomona.models.yolact import builders  # noqa: F401  (registers the named builders)
from pomona.models.yolact.model import YOLACT, build_yolact
from pomona.models.yolact.network import YOLACTNetwork
from pomona.models.yolact.postprocess import PostprocessConfig

__all__ = ["YOLACT", "YOLACTNetwork", "build_yolact", "PostprocessConfig"]
