"""Wide MBConv blocks in channel groups: the same outputs, no full-width tensor near the input,
the blocks chosen by their input stride, clear refusals."""

from __future__ import annotations

import io

import pytest
import torch
import torch.nn as nn

from pomona.models import build_model
from pomona.models.channel_groups import EXPORTED_MIN_BYTES, ChannelGroupedMBConv, group_wide_blocks
from pomona.models.efficientnet_lite import MBConvLite

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _block(in_ch, out_ch, stride, kernel=3, expand=6, seed=0):
    torch.manual_seed(seed)
    block = MBConvLite(in_ch, out_ch, kernel_size=kernel, stride=stride, expand_ratio=expand,
                       stochastic_depth_prob=0.0, norm_layer=nn.BatchNorm2d)
    for module in block.modules():  # non-trivial running statistics, so folding them is tested
        if isinstance(module, nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.2, 0.2)
    return block.eval()


@pytest.mark.parametrize("in_ch,out_ch,stride,kernel,size", [
    (16, 24, 2, 3, (37, 50)),   # TF-same padding on odd and even sides, no residual
    (24, 24, 1, 3, (20, 33)),   # residual
    (24, 40, 2, 5, (28, 28)),
])
@pytest.mark.parametrize("groups", [2, 4])
def test_grouped_block_gives_the_blocks_outputs(in_ch, out_ch, stride, kernel, size, groups):
    block = _block(in_ch, out_ch, stride, kernel)
    x = torch.randn(2, in_ch, *size)
    with torch.no_grad():
        expected = block(x)
        got = ChannelGroupedMBConv(block, groups)(x)
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, atol=2e-5, rtol=1e-5)


def _conv_widths(module, x):
    widths = []
    hooks = [m.register_forward_hook(lambda m, i, o: widths.append(o.shape[1]))
             for m in module.modules() if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        out = module(x)
    for hook in hooks:
        hook.remove()
    return out, widths


def test_no_conv_of_the_grouped_block_outputs_the_full_wide_tensor():
    block = _block(16, 24, 2)  # 96 wide channels
    _, widths = _conv_widths(ChannelGroupedMBConv(block, 4), torch.randn(1, 16, 32, 32))
    assert max(widths) == 24 and len(widths) == 12  # 4 groups x (expand, depthwise, project)


@pytest.mark.slow
def test_exported_graph_of_a_grouped_block_has_no_full_width_tensor():
    onnx = pytest.importorskip("onnx")
    block = _block(16, 24, 2)
    x = torch.randn(1, 16, 64, 96)

    def widest(module):
        buffer = io.BytesIO()
        torch.onnx.export(module, (x,), buffer, opset_version=17, dynamo=False)
        graph = onnx.shape_inference.infer_shapes(onnx.load_from_string(buffer.getvalue())).graph
        dims = [[d.dim_value for d in v.type.tensor_type.shape.dim] for v in graph.value_info]
        return max(d[1] for d in dims if len(d) == 4)

    assert widest(block) == 96
    assert widest(ChannelGroupedMBConv(block, 4)) == 24


def test_group_wide_blocks_picks_the_blocks_near_the_input_and_keeps_the_outputs():
    torch.manual_seed(0)
    network = build_model("solov2_edge_p34_slim", pretrained=False).network.eval()
    x = torch.rand(1, 3, 128, 160)
    with torch.no_grad():
        expected = network(x)
    done = group_wide_blocks(network, min_bytes=0)  # (in groups at any size)
    # Lite0: stage 2's two blocks (input strides 2 and 4) and stage 3's first (stride 4); not
    # stage 1 (no expand conv) nor anything at stride 8 and beyond
    assert [name.rsplit("body.", 1)[1] for name in done] == ["2.0", "2.1", "3.0"]
    assert sum(isinstance(m, ChannelGroupedMBConv) for m in network.modules()) == 3
    with torch.no_grad():
        got = network(x)
    for a, b in zip([*got[0], *got[1], got[2]], [*expected[0], *expected[1], expected[2]]):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_small_inputs_run_the_blocks_own_convs_large_ones_the_groups():
    block = _block(16, 24, 2)  # 96 wide channels
    grouped = ChannelGroupedMBConv(block, 4, min_bytes=96 * 32 * 32 * 4)  # the wide tensor of a 32x32 input
    for size, widest, convs in [((31, 32), 96, 3), ((32, 32), 24, 12), ((40, 56), 24, 12)]:
        x = torch.randn(1, 16, *size)
        assert grouped.wide_bytes(x) == 96 * size[0] * size[1] * 4
        assert grouped.wide_bytes(x.to(torch.bfloat16)) == 96 * size[0] * size[1] * 2
        with torch.no_grad():
            expected = block(x)
        got, widths = _conv_widths(grouped, x)
        assert (max(widths), len(widths)) == (widest, convs), size
        torch.testing.assert_close(got, expected, atol=2e-5, rtol=1e-5)


def test_group_wide_blocks_sets_the_size_threshold_and_does_not_group_twice():
    from pomona.inference.fusion import FusedConvAct

    network = build_model("solov2_edge_p34_slim", pretrained=False).network.eval()
    assert len(group_wide_blocks(network)) == 3
    assert {m.min_bytes for m in network.modules() if isinstance(m, ChannelGroupedMBConv)} == {EXPORTED_MIN_BYTES}
    assert group_wide_blocks(network) == []  # not the blocks the grouped ones keep, nor the grouped ones
    fused = build_model("solov2_edge_p34_slim", pretrained=False).network.eval()
    first = fused.backbone.body[2][0].block[0]
    first[0] = FusedConvAct(first[0], nn.ReLU6())  # as eager inference leaves it: no plain conv to slice
    assert [n.replace("backbone.body.", "") for n in group_wide_blocks(fused, min_bytes=0)] == ["2.1", "3.0"]


def test_training_mode_and_blocks_without_expand_are_refused():
    block = _block(16, 24, 2)
    with pytest.raises(ValueError, match="eval mode"):
        ChannelGroupedMBConv(block.train(), 4)
    with pytest.raises(TypeError, match="expand"):
        ChannelGroupedMBConv(_block(32, 16, 1, expand=1), 4)
    with pytest.raises(ValueError, match="equal groups"):
        ChannelGroupedMBConv(_block(16, 24, 2), 5)
    network = build_model("solov2_edge_p34_slim", pretrained=False).network
    with pytest.raises(ValueError, match="eval"):
        group_wide_blocks(network.train())
