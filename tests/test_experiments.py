"""The table runners (ablation, compare, learning-curve, foreground) end to end on tiny models and data.

Every run trains for 1-2 iterations on a handful of 48x64 images, so the whole file takes seconds.
"""

from __future__ import annotations

import json
import textwrap

import cv2
import numpy as np
import pytest
import torch

from pomona.data.sample import AnnotatedDataset, Instances, Sample
from pomona.engine.checkpoint import load_model
from pomona.engine.config import load_config
from pomona.engine.evaluate import evaluate
from pomona.errors import ConfigError
from pomona.experiments import tables
from pomona.experiments.tables import ForegroundSamples, Row

from test_engine_tiny_model import tiny_circles  # noqa: F401  (registers test_tiny_segmenter)

torch.set_num_threads(1)

_TINY = ["model.name=test_tiny_segmenter", "imports=[test_engine_tiny_model]", "solver.batch_size=2",
         "solver.epochs=1", "solver.warmup_iters=1", "solver.base_lr=0.05", "train.progress=false",
         "eval.max_overlays=0", "eval.flops=false"]


def _base(*extra):
    return load_config(None, [*_TINY, *extra])


def _same_numbers(summary, metrics):
    """The runner's summary against an independent evaluate() result."""
    kind = metrics["iou_type"]
    coco = metrics[kind] if kind == "segm" else metrics["bbox"]
    assert summary["map"] == pytest.approx(coco["AP50"])
    assert summary["coco_ap"] == pytest.approx(coco["AP"])
    assert summary["f1"] == pytest.approx(metrics["paper"]["f1"])
    assert summary["miou"] == pytest.approx(metrics["paper"]["miou_paper"])
    assert summary["score_threshold"] == pytest.approx(metrics["paper"]["score_threshold"])
    assert summary["params_m"] == pytest.approx(metrics["params"] / 1e6)


def _is_png(path):
    return open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_compare_writes_table_json_plot_with_the_numbers_evaluate_gives(tmp_path):
    train_data, val_data = tiny_circles(4, seed=0), tiny_circles(3, seed=7)
    spec = {"base": _base(), "rows": [Row("wide"), Row("narrow", kwargs={"width": 4})]}
    result = tables.run_compare(spec, tmp_path, train_dataset=train_data, val_dataset=val_data)
    files = result["files"]
    assert _is_png(files["plot"])
    payload = json.loads(open(files["json"]).read())
    markdown = open(files["markdown"]).read()
    assert "| F1 | mAP | COCO AP | mIoU | GFLOPs | Params (M) | FPS |" in markdown
    assert "mask AP50" in markdown and "paper's own numbers" in markdown
    assert [r["name"] for r in payload["rows"]] == ["wide", "narrow"]
    assert payload["rows"][1]["config"]["model"]["kwargs"] == {"width": 4}
    for row in payload["rows"]:
        assert row["threshold"]["source"] == "max-f1" and "maximise F1" in row["threshold"]["how"]
        # honest check: evaluate the row's checkpoint independently, with the same settings
        model = load_model(row["checkpoint"])
        metrics = evaluate(model, val_data, iou_threshold=0.5, flops=False, max_overlays=0)
        _same_numbers(row["summary"], metrics)
        assert f"| {row['name']} (`test_tiny_segmenter`) | {100 * row['summary']['f1']:.1f} | " \
               f"{100 * row['summary']['map']:.1f} |" in markdown
    assert payload["rows"][0]["summary"]["params_m"] > payload["rows"][1]["summary"]["params_m"]


def test_rows_are_skipped_on_rerun_redone_with_force_and_a_changed_config_is_refused(tmp_path):
    train_data, val_data = tiny_circles(4, seed=0), tiny_circles(2, seed=7)
    spec = {"base": _base(), "rows": [Row("a"), Row("b", kwargs={"width": 4})]}
    first = tables.run_compare(spec, tmp_path, train_dataset=train_data, val_dataset=val_data)
    result_file = tmp_path / "rows" / "a" / "result.json"
    before = result_file.stat().st_mtime_ns
    again = tables.run_compare(spec, tmp_path, train_dataset=train_data, val_dataset=val_data)
    assert [r["skipped"] for r in again["rows"]] == [True, True]
    quieter = {"base": _base("train.log_every=5", "train.device=cpu"), "rows": spec["rows"]}  # run-only settings
    assert all(r["skipped"] for r in tables.run_compare(quieter, tmp_path, train_dataset=train_data,
                                                        val_dataset=val_data)["rows"])
    assert result_file.stat().st_mtime_ns == before
    assert [r["summary"] for r in again["rows"]] == [r["summary"] for r in first["rows"]]
    # an interrupted experiment: one row's result lost -> only that row runs again
    (tmp_path / "rows" / "b" / "result.json").unlink()
    third = tables.run_compare(spec, tmp_path, train_dataset=train_data, val_dataset=val_data)
    assert [r["skipped"] for r in third["rows"]] == [True, False]
    changed = {"base": _base("solver.base_lr=0.01"), "rows": spec["rows"]}
    with pytest.raises(ConfigError, match="different config"):
        tables.run_compare(changed, tmp_path, train_dataset=train_data, val_dataset=val_data)
    forced = tables.run_compare(changed, tmp_path, train_dataset=train_data, val_dataset=val_data, force=True)
    assert [r["skipped"] for r in forced["rows"]] == [False, False]


def test_ablation_rows_on_the_tiny_solov2_with_attention_variants(tmp_path):
    base = _base("model.name=solov2_tiny", "model.kwargs={min_size: 64, max_size: 64}")
    rows = [Row("baseline", kwargs={"attention": "none"}), Row("both", kwargs={"attention": "both"})]
    result = tables.run_ablation({"base": base, "rows": rows}, tmp_path,
                                 train_dataset=tiny_circles(2, seed=0), val_dataset=tiny_circles(2, seed=3))
    payload = json.loads(open(result["files"]["json"]).read())
    assert [r["kwargs"]["attention"] for r in payload["rows"]] == ["none", "both"]
    # each row is the model its kwargs build (the Att-Blocks change the parameter count)
    from pomona.engine.evaluate import count_parameters
    from pomona.models import build_model

    for row in payload["rows"]:
        expected = count_parameters(build_model("solov2_tiny", num_classes=1, **row["kwargs"]))
        assert row["summary"]["params_m"] == pytest.approx(expected / 1e6)
    assert payload["rows"][0]["summary"]["params_m"] != payload["rows"][1]["summary"]["params_m"]
    # the paper's Table 3 numbers are attached by row name
    assert payload["rows"][0]["paper"] == {"f1": 86.1, "map": 86.5}
    markdown = open(result["files"]["markdown"]).read()
    assert "| Row | Model | F1 | mAP | COCO AP | Params (M) | paper F1 | paper mAP |" in markdown
    assert "| both | `solov2_tiny` (attention=both) |" in markdown and "| 88.5 | 90.1 |" in markdown
    assert _is_png(result["files"]["plot"])


def test_learning_curve_subsets_have_the_sizes_and_differ_across_repeats(tmp_path):
    base = _base("data.train.source=factory", "data.train.factory=test_engine_tiny_model:tiny_circles",
                 "data.train.kwargs={num_images: 8, seed: 0}", "data.val.source=factory",
                 "data.val.factory=test_engine_tiny_model:tiny_circles", "data.val.kwargs={num_images: 2, seed: 9}")
    spec = {"base": base, "rows": [], "sizes": [2, 4, 50], "repeats": 2, "subset_seed": 3}
    result = tables.run_learning_curve(spec, tmp_path)
    payload = json.loads(open(result["files"]["json"]).read())
    assert payload["sizes"] == [2, 4, 8] and payload["train_set_size"] == 8  # 50 capped to the training set
    rows = payload["rows"]
    assert len(rows) == 3 * 2
    ids = {(r["size"], r["repeat"]): r["subset_image_ids"] for r in rows}
    for (size, _), image_ids in ids.items():
        assert len(image_ids) == len(set(image_ids)) == size
    assert set(ids[(2, 0)]) != set(ids[(2, 1)]) and set(ids[(4, 0)]) != set(ids[(4, 1)])
    assert sorted(ids[(8, 0)]) == list(range(1, 9))
    # the recorded config reproduces the subset through the engine's own data.train limit / subset_seed
    from pomona.engine.data import build_dataset

    for r in rows:
        again = build_dataset(r["config"]["data"]["train"])
        assert [int(again[i].image_id) for i in range(len(again))] == r["subset_image_ids"]
    for point in payload["curve"]:
        values = [r["summary"]["map"] for r in rows if r["size"] == point["size"]]
        assert point["map"]["mean"] == pytest.approx(np.mean(values))
        assert point["map"]["std"] == pytest.approx(np.std(values, ddof=1))
    assert "+-" in open(result["files"]["markdown"]).read() and _is_png(result["files"]["plot"])


# ---------------------------------------------------------------------------------- foreground
def rgbd_discs(num_images: int = 4, seed: int = 0, height: int = 48, width: int = 64) -> AnnotatedDataset:
    """Discs with depth: a near disc (0.8 m), a far one (3 m), background at 2.5 m, holes with no depth."""
    rng = np.random.default_rng(seed)
    records = [{"image_id": i + 1, "file_name": f"{i:03d}.png", "seed": int(rng.integers(1 << 30))}
               for i in range(num_images)]

    def load(record) -> Sample:
        r = np.random.default_rng(record["seed"])
        image = r.integers(30, 120, (height, width, 3)).astype(np.uint8)
        depth = np.full((height, width), 2.5, np.float32)
        masks = []
        for z in (3.0, 0.8):  # far first: the near disc occludes it
            m = np.zeros((height, width), np.uint8)
            cv2.circle(m, (int(r.integers(10, width - 10)), int(r.integers(10, height - 10))), 7, 1, -1)
            m = m.astype(bool)
            image[m] = (200, 30, 30)
            depth[m] = z
            masks = [old & ~m for old in masks] + [m]
        depth[r.random((height, width)) < 0.05] = 0.0  # pixels without depth
        depth[0, :4] = 1.2  # exactly at the threshold: kept
        masks_arr = np.array(masks)
        from pomona.ops.masks import masks_to_boxes

        inst = Instances(masks_to_boxes(masks_arr), np.zeros(2, np.int64), masks_arr)
        return Sample(image=image, instances=inst, depth=depth, image_id=record["image_id"],
                      file_name=record["file_name"])

    return AnnotatedDataset(["apple"], records, load, source="rgbd_discs", has_masks=True)


def test_foreground_wrapper_zeroes_exactly_the_far_and_missing_pixels():
    data = rgbd_discs(2, seed=1)
    fg = ForegroundSamples(data, foreground=True, max_depth=1.2)
    original = ForegroundSamples(data, foreground=False, max_depth=1.2)
    for i in range(len(data)):
        raw, out, orig = data[i], fg[i], original[i]
        removed = (raw.depth == 0) | (raw.depth > 1.2)
        assert removed.any() and (~removed).any()
        assert np.array_equal(out.image[removed], np.zeros((int(removed.sum()), 3), np.uint8))
        assert np.array_equal(out.image[~removed], raw.image[~removed])
        assert np.array_equal(orig.image, raw.image)  # the Original-RGB arm keeps the image
        assert np.array_equal(orig.instances.masks, out.instances.masks)  # same ground truth in both arms
    # min_visible drops the far disc (all its pixels are beyond 1.2 m) in both arms alike
    kept = ForegroundSamples(data, foreground=False, max_depth=1.2, min_visible=0.5)[0]
    assert len(kept.instances) == 1 and kept.instances.masks[0].sum() > 0
    assert np.array_equal(kept.instances.masks[0], data[0].instances.masks[1])  # the near one


def test_foreground_experiment_trains_and_evaluates_both_inputs(tmp_path):
    spec = {"base": _base(), "rows": [Row("tiny")], "max_depth": 1.2, "min_visible": 0.5}
    result = tables.run_foreground(spec, tmp_path, train_dataset=rgbd_discs(4, seed=0),
                                   val_dataset=rgbd_discs(2, seed=5))
    payload = json.loads(open(result["files"]["json"]).read())
    assert [(r["model_row"], r["input"]) for r in payload["rows"]] == [("tiny", "original"), ("tiny", "foreground")]
    assert payload["rows"][0]["summary"]["num_gt"] == payload["rows"][1]["summary"]["num_gt"] == 2
    val_fg = ForegroundSamples(rgbd_discs(2, seed=5), foreground=True, max_depth=1.2, min_visible=0.5)
    metrics = evaluate(load_model(payload["rows"][1]["checkpoint"]), val_fg, flops=False, max_overlays=0)
    _same_numbers(payload["rows"][1]["summary"], metrics)
    markdown = open(result["files"]["markdown"]).read()
    assert "| tiny (`test_tiny_segmenter`) | Original-RGB |" in markdown and "| Foreground-RGB |" in markdown
    assert _is_png(result["files"]["plot"])


# ------------------------------------------------------------------------------------------ CLI
def test_cli_lists_the_experiments(capsys):
    from pomona.cli import main

    with pytest.raises(SystemExit):
        main(["experiment", "--help"])
    text = capsys.readouterr().out
    for name in ("ablation", "compare", "learning-curve", "foreground", "localization"):
        assert name in text


def test_cli_compare_from_a_file_then_evaluate_given_checkpoints(tmp_path, capsys):
    from pomona.cli import main

    exp = tmp_path / "exp.yaml"
    exp.write_text(textwrap.dedent(f"""\
        experiment: compare
        overrides: {json.dumps(_TINY)}
        rows:
          - {{name: a}}
          - {{name: b, kwargs: {{width: 4}}}}
        """))
    data = ["data.train.source=factory", "data.train.factory=test_engine_tiny_model:tiny_circles",
            "data.train.kwargs={num_images: 4}", "data.val.source=factory",
            "data.val.factory=test_engine_tiny_model:tiny_circles", "data.val.kwargs={num_images: 2, seed: 4}"]
    assert main(["experiment", "compare", str(exp), *data, "--out", str(tmp_path / "run"), "--json"]) == 0
    trained = json.loads(capsys.readouterr().out)
    ckpt = trained["rows"][0]["checkpoint"]
    assert main(["experiment", "compare", str(exp), *data, "--rows", "a", "--out", str(tmp_path / "eval_only"),
                 "--checkpoints", f"a={ckpt}", "--json"]) == 0
    evaluated = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in evaluated["rows"]] == ["a"] and evaluated["rows"][0]["trained"] is False
    for key in ("map", "coco_ap", "f1", "miou"):
        assert evaluated["rows"][0]["summary"][key] == pytest.approx(trained["rows"][0]["summary"][key])
    assert not (tmp_path / "eval_only" / "rows" / "a" / "checkpoint_last.pt").exists()
    assert main(["experiment", "ablation", str(exp), *data, "--out", str(tmp_path / "x")]) == 2  # wrong runner
    assert "not 'ablation'" in capsys.readouterr().err


# ------------------------------------------------------------------------------ experiment files
def test_every_experiment_file_in_the_repo_loads_and_names_registered_models():
    from pathlib import Path

    from pomona.models import list_models

    files = sorted((Path(__file__).resolve().parents[1] / "configs" / "experiments").glob("*.yaml"))
    kinds = set()
    for path in files:
        data_paths = [] if "cpu" in path.name else ["data.train.path=train.json", "data.val.path=val.json"]
        spec = tables.load_experiment(path, data_paths)
        assert spec["experiment"] in tables.EXPERIMENT_KINDS, path.name
        assert "pomona experiment " + spec["experiment"] in path.read_text(), f"{path.name}: document the command"
        kinds.add(spec["experiment"])
        for row in spec["rows"]:
            assert tables.row_config(spec["base"], row)["model"]["name"] in set(list_models()), (path.name, row.name)
    assert kinds == set(tables.EXPERIMENT_KINDS)
    paper_ablation = tables.load_experiment(files[0].parent / "ablation_paper.yaml", ["data.train.path=a",
                                                                                     "data.val.path=b"])
    assert [r.name for r in paper_ablation["rows"]] == list(tables.PAPER_TABLE3)
    assert [r.paper for r in paper_ablation["rows"]] == list(tables.PAPER_TABLE3.values())


def test_bad_experiment_files_are_reported_with_their_name(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("experiment: compare\nrowz: []\n")
    with pytest.raises(ConfigError, match="bad.yaml.*unknown keys.*rowz"):
        tables.load_experiment(bad)
    bad.write_text("experiment: compare\nrows: [{name: a, modle: x}]\n")
    with pytest.raises(ConfigError, match="row 'a': unknown keys"):
        tables.load_experiment(bad, ["model.name=test_tiny_segmenter"])
    bad.write_text("experiment: compare\nrows: [{name: a}, {name: a}]\n")
    with pytest.raises(ConfigError, match="distinct"):
        tables.load_experiment(bad, ["model.name=test_tiny_segmenter"])
    with pytest.raises(ConfigError, match="not found"):
        tables.load_experiment(tmp_path / "missing.yaml")


def test_an_interrupted_row_resumes_its_training_on_rerun(tmp_path):
    from pomona.engine.train import train

    train_data, val_data = tiny_circles(4, seed=0), tiny_circles(2, seed=7)
    base = _base("solver.epochs=2")
    row = Row("a")
    row_dir = tmp_path / "rows" / "a"
    partial = tables.merge_config(tables.row_config(base, row), {"train": {"stop_after_iters": 1, "evaluate": False}})
    assert train(partial, train_dataset=train_data, out_dir=row_dir)["iteration"] == 1  # as if stopped by Ctrl-C
    result = tables.run_compare({"base": base, "rows": [row]}, tmp_path, train_dataset=train_data,
                                val_dataset=val_data)
    training = result["rows"][0]["training"]
    assert training["resumed"] is True and training["iteration"] == training["total_iterations"] == 4


def test_learning_curve_with_equal_iterations_stretches_the_schedule(tmp_path):
    spec = {"base": _base("solver.milestones=[1]"), "rows": [], "sizes": [2, 4, 8], "repeats": 1,
            "equal_iterations": True}
    result = tables.run_learning_curve(spec, tmp_path, train_dataset=tiny_circles(8, seed=0),
                                       val_dataset=tiny_circles(2, seed=9))
    # the full set: 8 images / batch 2 = 4 iterations in 1 epoch; a subset of n images trains 8/n epochs
    assert [r["training"]["iteration"] for r in result["rows"]] == [4, 4, 4]
    assert [r["config"]["solver"]["epochs"] for r in result["rows"]] == [4, 2, 1]
    assert [r["config"]["solver"]["milestones"] for r in result["rows"]] == [[4], [2], [1]]
    assert "stretched" in open(result["files"]["markdown"]).read()


def test_compare_runs_the_papers_rcnn_baselines_beside_solov2(tmp_path):
    """Issue 7: the R-CNN baselines go through the same train / val / experiment path as SOLOv2."""
    train_data, val_data = tiny_circles(2, seed=0), tiny_circles(2, seed=7)
    small = {"min_size": 64, "max_size": 64}
    rows = [Row("ZF", model="faster_rcnn_zf", kwargs=dict(small, anchor_sizes=(8, 16, 32))),
            Row("Mask R-CNN", model="mask_rcnn_r50_fpn", kwargs=small),
            Row("SOLOv2", model="solov2_tiny", kwargs=small)]
    spec = {"base": _base("solver.epochs=1", "solver.base_lr=0.001"), "rows": rows}
    result = tables.run_compare(spec, tmp_path, train_dataset=train_data, val_dataset=val_data)
    payload = json.loads(open(result["files"]["json"]).read())
    markdown = open(result["files"]["markdown"]).read()
    by_name = {r["name"]: r for r in payload["rows"]}
    assert set(by_name) == {"ZF", "Mask R-CNN", "SOLOv2"}
    assert by_name["ZF"]["summary"]["params_m"] == pytest.approx(58.903223, abs=1e-5)  # 2 classes
    assert by_name["Mask R-CNN"]["summary"]["params_m"] == pytest.approx(43.975515, abs=1e-5)
    for name in by_name:
        assert f"| {name} (`" in markdown
    assert "(box)" in markdown  # the box-only row says its mAP is box AP50
