"""The one FLOP counter (pomona.engine.flops) against FLOPs counted by hand, and its callers agree with it."""

import torch
import torch.nn as nn

from pomona.engine.flops import count_flops, count_flops_by_module


def test_conv2d_flops_equal_two_multiply_adds_per_output_tap():
    conv = nn.Conv2d(3, 8, kernel_size=3, padding=1, stride=2, bias=False)
    x = torch.zeros(2, 3, 10, 12)
    # Output 2 x 8 x 5 x 6; each output value takes 3 * 3 * 3 multiply-adds.
    out_h, out_w = (10 + 2 - 3) // 2 + 1, (12 + 2 - 3) // 2 + 1
    assert (out_h, out_w) == (5, 6)
    expected = 2 * (2 * 8 * out_h * out_w) * (3 * 3 * 3)
    assert count_flops(lambda: conv(x)) == expected


def test_linear_flops_and_per_module_split():
    model = nn.Sequential(nn.Linear(20, 7, bias=False), nn.ReLU(), nn.Linear(7, 4, bias=False))
    x = torch.zeros(5, 20)
    first, second = 2 * 5 * 20 * 7, 2 * 5 * 7 * 4  # rows x in x out multiply-adds, twice
    assert count_flops(lambda: model(x)) == first + second
    per_module = count_flops_by_module(lambda: model(x), depth=2)
    assert per_module["Global"] == first + second
    assert per_module["Sequential.0"] == first and per_module["Sequential.2"] == second
    assert per_module.get("Sequential.1", 0) == 0  # element-wise ops are not counted


def test_evaluation_and_model_info_count_through_the_same_counter():
    from pomona.engine.evaluate import _forward_flops
    from pomona.model_info import count_flops as model_flops
    from pomona.models import build_model

    torch.manual_seed(0)
    model = build_model("solov2_tiny").eval()
    network_x = torch.zeros(1, 3, 128, 160)
    assert model_flops(model, (128, 160)) == count_flops(lambda: model.network(network_x)) > 0
    image = torch.rand(3, 96, 80)
    assert _forward_flops(model, image) == count_flops(lambda: model([image])) > 0
