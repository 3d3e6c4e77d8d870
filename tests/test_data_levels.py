"""`pomona data info --input-size [--model]`: box sizes at the network input size and the SOLOv2 level
each object trains, checked against an independent numpy count on a small COCO file written here."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pomona.cli import main
from pomona.ops.levels import DEFAULT_OVERLAP
from test_formats import rgb_image, write_png

STANDARD = ((1, 96), (48, 192), (96, 384), (192, 768), (384, 2048))
GRIDS = [40, 36, 24, 16, 12]
IMAGES = {"land.png": (200, 150), "port.png": (100, 300)}  # name -> (width, height): two resize factors
NUM_LEVELS = 5


def _boxes():
    """20 boxes with distinct sizes spread over a decade (10 per image), (image, x, y, w, h)."""
    rng = np.random.default_rng(7)
    out = []
    for k, side in enumerate(np.geomspace(4, 90, 20)):
        name = list(IMAGES)[k % 2]
        aspect = float(rng.uniform(0.7, 1.4))
        w, h = side * math.sqrt(aspect), side / math.sqrt(aspect)
        width, height = IMAGES[name]
        w, h = min(w, width - 1), min(h, height - 1)
        out.append((name, 0.5, 0.5, float(w), float(h)))
    return out


BOXES = _boxes()


@pytest.fixture()
def coco(tmp_path):
    images, anns = [], []
    for i, (name, (width, height)) in enumerate(IMAGES.items(), start=1):
        write_png(tmp_path / name, rgb_image(i, height, width))
        images.append({"id": i, "file_name": name, "width": width, "height": height})
    ids = {name: i for i, name in enumerate(IMAGES, start=1)}
    for name, x, y, w, h in BOXES:
        anns.append({"id": len(anns) + 1, "image_id": ids[name], "category_id": 1, "bbox": [x, y, w, h], "iscrowd": 0})
    path = tmp_path / "levels.json"
    path.write_text(json.dumps({"images": images, "annotations": anns, "categories": [{"id": 1, "name": "apple"}]}))
    return path


def run_cli(capsys, *argv):
    capsys.readouterr()
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def resized_sizes(min_size, max_size):
    """Independent: sqrt(w*h) of each box times its image's torchvision resize factor."""
    out = []
    for name, _, _, w, h in BOXES:
        width, height = IMAGES[name]
        factor = min(min_size / min(width, height), max_size / max(width, height))
        out.append(math.sqrt(w * h) * factor)
    return np.array(out)


def independent_counts(sizes, ranges):
    hits = np.array([[lo <= s <= hi for s in sizes] for lo, hi in ranges])
    return hits.sum(1).tolist(), int((hits.sum(0) == 0).sum()), float(hits.sum(0).mean())


@pytest.mark.parametrize("flag, min_size, max_size", [("320", 320, 320), ("400x300", 300, 400)])
def test_sizes_at_the_input_size_are_the_native_sizes_times_the_resize_factor(coco, capsys, flag, min_size, max_size):
    code, out, _ = run_cli(capsys, "data", "info", coco, "--input-size", flag, "--json")
    assert code == 0
    info = json.loads(out)
    assert info["input_size"] == {"min_size": min_size, "max_size": max_size, "source": "--input-size"}
    expected = resized_sizes(min_size, max_size)
    factors = [min(min_size / min(w, h), max_size / max(w, h)) for w, h in IMAGES.values()]
    assert info["resize_scale"] == {"min": pytest.approx(min(factors)), "max": pytest.approx(max(factors))}
    got = info["levels"]["box_size"]
    for p in (0, 5, 25, 50, 75, 95, 100):
        assert got["percentiles"][f"p{p}"] == pytest.approx(float(np.percentile(expected, p)))
    assert got["mean"] == pytest.approx(float(expected.mean()))
    # the native section is untouched by the flag
    native = np.array([math.sqrt(w * h) for *_, w, h in BOXES])
    assert info["box_size"]["percentiles"]["p50"] == pytest.approx(float(np.median(native)))


def test_level_counts_against_an_independent_count(coco, capsys):
    code, out, _ = run_cli(capsys, "data", "info", coco, "--input-size", "320", "--json")
    assert code == 0
    levels = json.loads(out)["levels"]
    sizes = resized_sizes(320, 320)
    assert levels["grids"] == GRIDS
    for key, ranges in (("standard", STANDARD), ("auto", [r["range"] for r in levels["auto"]["levels"]])):
        counts, outside, per_object = independent_counts(sizes, ranges)
        rows = levels[key]["levels"]
        assert [r["count"] for r in rows] == counts, key
        assert [r["grid"] for r in rows] == GRIDS and [r["level"] for r in rows] == list(range(NUM_LEVELS))
        assert levels[key]["outside"] == outside and levels[key]["levels_per_instance"] == pytest.approx(per_object)
    assert [tuple(r["range"]) for r in levels["standard"]["levels"]] == [tuple(map(float, r)) for r in STANDARD]
    assert levels["model"] is None


def test_derived_ranges_give_each_level_an_equal_share(coco, capsys):
    code, out, _ = run_cli(capsys, "data", "info", coco, "--input-size", "320", "--json")
    assert code == 0
    auto = json.loads(out)["levels"]["auto"]
    ranges = [r["range"] for r in auto["levels"]]
    assert ranges[0][0] == 1.0 and ranges[-1][1] == 2048.0 and auto["outside"] == 0
    assert auto["overlap"] == DEFAULT_OVERLAP
    # Undo the widening: level i owns [low_i * overlap, high_i / overlap) (the ends: everything).
    sizes = resized_sizes(320, 320)
    edges = [0.0] + [lo * DEFAULT_OVERLAP for lo, _ in ranges[1:]] + [math.inf]
    tops = [hi / DEFAULT_OVERLAP for _, hi in ranges[:-1]]
    assert edges[1:-1] == pytest.approx(tops, abs=0.1)  # the bands meet where the ranges were widened from
    share = len(sizes) / NUM_LEVELS
    for i in range(NUM_LEVELS):
        own = int(((sizes >= edges[i]) & (sizes < edges[i + 1])).sum())
        assert abs(own - share) <= 1, (i, own, share)
    # overlap means the levels train more objects than the bands own, never fewer
    assert auto["levels_per_instance"] > 1.0


def test_text_output_adds_the_level_lines_and_keeps_the_others(coco, capsys, tmp_path):
    code, plain, _ = run_cli(capsys, "data", "info", coco)
    assert code == 0 and "input size" not in plain and "levels std" not in plain
    code, out, _ = run_cli(capsys, "data", "info", coco, "--input-size", "320", "--plot", tmp_path / "p.png")
    assert code == 0
    lines = out.splitlines()
    assert [ln for ln in lines if ln in plain.splitlines()] == plain.splitlines()  # same lines, same order
    new = [ln for ln in lines if ln not in plain.splitlines()]
    assert new[0].startswith("input size   shorter side 320, longer side at most 320 (from --input-size)")
    assert new[1].startswith("input boxes  sqrt(w*h) px:")
    counts, outside, per_object = independent_counts(resized_sizes(320, 320), STANDARD)
    assert new[2] == ("levels std   " + ", ".join(f"L{i} S{g} {lo}-{hi}: {n}" for i, (g, (lo, hi), n) in
                                                 enumerate(zip(GRIDS, STANDARD, counts)))
                      + f"; outside all: {outside}; levels per object {per_object:.2f}")
    assert new[3].startswith("levels auto  L0 S40 1-") and new[-1].startswith("plot ")
    assert (tmp_path / "p.png").stat().st_size > 1000
    code, plain_json, _ = run_cli(capsys, "data", "info", coco, "--json")
    assert "levels" not in json.loads(plain_json) and "input_size" not in json.loads(plain_json)


def test_model_grids_and_input_size(coco, capsys):
    code, out, _ = run_cli(capsys, "data", "info", coco, "--model", "solov2_tiny", "--json")
    assert code == 0
    info = json.loads(out)
    assert info["model"] == "solov2_tiny" and info["levels"]["grids"] == [12, 10, 8, 6, 4]
    assert info["input_size"] == {"min_size": 128, "max_size": 128, "source": "the model's defaults"}
    sizes = resized_sizes(128, 128)
    assert info["levels"]["box_size"]["percentiles"]["p100"] == pytest.approx(float(sizes.max()))
    assert [r["count"] for r in info["levels"]["standard"]["levels"]] == independent_counts(sizes, STANDARD)[0]
    code, out, _ = run_cli(capsys, "data", "info", coco, "--model", "solov2_tiny", "--input-size", "64", "--json")
    assert code == 0 and json.loads(out)["input_size"]["source"] == "--input-size"


def test_model_with_other_scale_ranges_and_not_a_solov2(coco, capsys, tmp_path):
    from test_engine_tiny_model import tiny_circles  # noqa: F401  (registers test_tiny_segmenter)

    from pomona.engine.checkpoint import save_checkpoint
    from pomona.models import build_model

    ranges = [[1, 20], [15, 40], [30, 60], [50, 90], [80, 2048]]
    model = build_model("solov2_tiny", scale_ranges=ranges, min_size=96, max_size=96)
    ckpt = save_checkpoint(tmp_path / "m.pt", model, model_name="solov2_tiny",
                           model_kwargs={"scale_ranges": ranges, "min_size": 96, "max_size": 96})
    code, out, _ = run_cli(capsys, "data", "info", coco, "--model", ckpt, "--json")
    assert code == 0
    info = json.loads(out)
    assert info["input_size"] == {"min_size": 96, "max_size": 96, "source": "the checkpoint"}
    rows = info["levels"]["model"]["levels"]
    assert [r["range"] for r in rows] == [[float(lo), float(hi)] for lo, hi in ranges]
    assert [r["count"] for r in rows] == independent_counts(resized_sizes(96, 96), ranges)[0]
    code, _, err = run_cli(capsys, "data", "info", coco, "--model", "test_tiny_segmenter")
    assert code == 2 and "'test_tiny_segmenter' is not a SOLOv2 model" in err
