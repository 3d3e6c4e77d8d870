"""Mixed training data (``data.train.source: mixed``): the per-epoch draw, its config, exact resume."""

from __future__ import annotations

import json
import os
import textwrap
from collections import Counter

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from pomona.data.sample import AnnotatedDataset, Instances, Sample
from pomona.engine.config import dump_config, load_config
from pomona.engine.data import (AugmentedDataset, ConcatenatedDataset, MixedDataset, build_dataset, collate,
                                format_mixture_summary)
from pomona.engine.train import train
from pomona.errors import CheckpointError, ConfigError

from test_engine_tiny_model import tiny_circles


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _tags(name, n):
    """A part whose item j is ``(name, j)``: what a draw picked is read off the item itself."""
    return [(name, j) for j in range(n)]


def _drawn(mixed):
    return [mixed[i] for i in range(len(mixed))]


# ----------------------------------------------------------------------------- the draw

def test_the_draw_is_a_function_of_seed_epoch_and_index_and_changes_with_the_epoch():
    parts = [_tags("a", 5), _tags("b", 9)]
    first, second = MixedDataset(parts, [1.0, 2.0], 12, seed=3), MixedDataset(parts, [1.0, 2.0], 12, seed=3)
    assert len(first) == 12
    epoch0 = _drawn(first)
    assert _drawn(second) == epoch0
    first.set_epoch(1)
    epoch1 = _drawn(first)
    assert epoch1 != epoch0
    first.set_epoch(3)
    second.set_epoch(3)  # straight to epoch 3, as a resumed run does: no state carried between epochs
    assert _drawn(first) == _drawn(second)
    first.set_epoch(0)
    assert _drawn(first) == epoch0
    assert _drawn(MixedDataset(parts, [1.0, 2.0], 12, seed=4)) != epoch0
    assert first[-1] == first[11] and first[2:4] == epoch0[2:4]
    with pytest.raises(IndexError):
        first[12]
    assert len(MixedDataset(parts)) == 14  # default epoch_size: the sum of the parts' lengths


@pytest.mark.parametrize("epoch", [0, 1])
def test_shares_follow_the_weights(epoch):
    weights, n = [1.0, 2.0, 0.5], 20000
    mixed = MixedDataset([_tags("a", 30), _tags("b", 500), _tags("c", 7)], weights, n, seed=0)
    mixed.set_epoch(epoch)
    counts = Counter(name for name, _ in _drawn(mixed))  # counted from the items, not the mixture's tables
    for name, weight in zip("abc", weights):
        p = weight / sum(weights)
        sd = np.sqrt(n * p * (1 - p))  # binomial: each index draws the part independently
        assert abs(counts[name] - n * p) < 4 * sd, (name, counts[name], n * p, sd)
    shares = [part["share"] for part in mixed.summary()["parts"]]
    assert shares == pytest.approx([w / sum(weights) for w in weights])


def test_a_part_is_drawn_without_replacement_within_an_epoch():
    mixed = MixedDataset([_tags("big", 50), _tags("small", 7)], [1.0, 1.0], 40, seed=1)
    for epoch in range(5):
        mixed.set_epoch(epoch)
        drawn = _drawn(mixed)
        big = [j for name, j in drawn if name == "big"]
        small = Counter(j for name, j in drawn if name == "small")
        assert 0 < len(big) < 50 and len(set(big)) == len(big)  # fewer draws than items: no repeats
        assert len(small) == 7 and sum(small.values()) > 7  # more draws than items: every item, in passes
        assert max(small.values()) - min(small.values()) <= 1


class _Part(list):
    def __init__(self, items, categories, masks_derived=None):
        super().__init__(items)
        self.categories, self.masks_derived = categories, masks_derived


def test_categories_masks_info_and_summary():
    mixed = MixedDataset([_Part(_tags("a", 4), ["apple"], "ellipse"), _Part(_tags("b", 2), ["apple"])],
                         [3.0, 1.0], 8, seed=0, names=["real", "synthetic"])
    assert mixed.categories == ["apple"] and mixed.part_masks_derived == ["ellipse", None]
    assert mixed.masks_derived == "ellipse (1 of 2 parts)" and mixed.datasets[1] == _tags("b", 2)
    summary = mixed.summary()
    rows = [(p["name"], p["length"], p["weight"]) for p in summary["parts"]]
    assert rows == [("real", 4, 3.0), ("synthetic", 2, 1.0)]
    assert summary["parts"][0]["expected_per_epoch"] == pytest.approx(6.0)
    assert summary["parts"][1]["expected_passes"] == pytest.approx(1.0)
    text = format_mixture_summary(summary)
    assert "real: 4 images, weight 3, 75.0% of each epoch (~6 images, 1.50 passes), masks derived" in text
    json.dumps(summary)  # stored in a JSON file and in checkpoints
    with pytest.raises(ConfigError, match=r"same category names.*real has \['apple'\], synthetic has \['pear'\]"):
        MixedDataset([_Part([1], ["apple"]), _Part([2], ["pear"])], names=["real", "synthetic"])
    with pytest.raises(ConfigError, match="weight must be > 0"):
        MixedDataset([[1], [2]], [1.0, 0.0])


def pear_circles(num_images: int = 2):
    circles = tiny_circles(num_images)
    return AnnotatedDataset(["pear"], circles.records, circles._loader, source="pears", has_masks=True)


_CIRCLES = "test_engine_tiny_model:tiny_circles"


def test_build_dataset_mixes_for_training_and_concatenates_for_validation():
    spec = {"source": "mixed", "epoch_size": 7, "datasets": [
        {"source": "factory", "factory": _CIRCLES, "kwargs": {"num_images": 3, "seed": 1}, "weight": 2.0},
        {"source": "factory", "factory": _CIRCLES, "kwargs": {"num_images": 4, "seed": 2}, "limit": 2}]}
    mixed = build_dataset(spec, seed=5)
    assert isinstance(mixed, MixedDataset) and len(mixed) == 7 and mixed.seed == 5
    assert mixed.lengths == [3, 2] and mixed.weights == [2.0, 1.0] and mixed.categories == ["apple"]
    assert mixed.names[1] == f"data.train.datasets[1] (factory {_CIRCLES} num_images=4 seed=2 limit=2)"
    val = build_dataset(spec, "data.val")
    assert isinstance(val, ConcatenatedDataset) and len(val) == 5
    parts = [tiny_circles(3, seed=1), tiny_circles(2, seed=2)]
    expected = [parts[0][i] for i in range(3)] + [parts[1][i] for i in range(2)]
    assert all(np.array_equal(val[i].image, s.image) for i, s in enumerate(expected))
    assert np.array_equal(val[-1].image, expected[-1].image)
    bad = dict(spec, datasets=[spec["datasets"][0], {"source": "factory", "factory": "test_mixed_data:pear_circles"}])
    with pytest.raises(ConfigError, match=r"data\.train\.datasets\[0\] .*has \['apple'\], "
                                          r"data\.train\.datasets\[1\] .*has \['pear'\]"):
        build_dataset(bad)


class _Numbered:
    """Part ``base``: item j is a blank 8x8 image with ``image_id = base + j``."""

    def __init__(self, base, n):
        self.base, self.n = base, n

    def __len__(self):
        return self.n

    def __getitem__(self, j):
        if not 0 <= j < self.n:
            raise IndexError(j)
        return Sample(np.zeros((8, 8, 3), np.uint8), Instances.empty(8, 8, with_masks=True), image_id=self.base + j)


def test_dataloader_workers_see_the_epoch_set_before_the_iterator():
    mixed = MixedDataset([_Numbered(100, 5), _Numbered(200, 3)], [1.0, 1.0], 10, seed=2)
    dataset = AugmentedDataset(mixed, None, seed=2)
    loader = DataLoader(dataset, batch_size=4, num_workers=1, collate_fn=collate)
    seen = []
    for epoch in range(2):
        dataset.set_epoch(epoch)  # forwarded to the mixture, then copied into the worker by iter(loader)
        ids = [int(t["image_id"]) for _, targets in loader for t in targets]
        assert ids == [s.image_id for s in _drawn(mixed)], epoch
        seen.append(ids)
    assert seen[0] != seen[1]


# ----------------------------------------------------------------------------- config

_MIXED = ["data.train.source=mixed",
          "data.train.datasets=[{source: synthetic, kwargs: {num: 2}}, {source: folder, path: a.json, weight: 2}]"]


def test_mixed_config_defaults_overrides_and_round_trip(tmp_path):
    cfg = load_config(None, [*_MIXED, "data.train.epoch_size=50", "data.train.datasets[1].weight=0.25",
                             "data.train.datasets[0].kwargs.seed=3", "data.train.datasets[2]={source: synthetic}"])
    parts = cfg["data"]["train"]["datasets"]
    assert [p["weight"] for p in parts] == [1.0, 0.25, 1.0] and parts[0]["kwargs"] == {"num": 2, "seed": 3}
    assert parts[2]["limit"] is None and cfg["data"]["train"]["epoch_size"] == 50
    again = tmp_path / "dumped.yaml"
    again.write_text(dump_config(cfg))
    assert load_config(again) == cfg


@pytest.mark.parametrize("override, fragment", [
    ("data.train.datasets[1].pathh=b.json", "unknown key 'data.train.datasets[1].pathh' (did you mean 'path'?)"),
    ("data.train.datasets[0].weight=0", "data.train.datasets[0].weight must be a number > 0"),
    ("data.train.datasets[0].weight=heavy", "data.train.datasets[0].weight must be int or float"),
    ("data.train.datasets[0].limit=0", "data.train.datasets[0].limit must be >= 1"),
    ("data.train.datasets[1].path=null", "data.train.datasets[1].path is required"),
    ("data.train.datasets[0].source=mixed", "data.train.datasets[0].source must be one of folder, synthetic, factory"),
    ("data.train.datasets[0].source=null", "data.train.datasets[0].source is required"),
    ("data.train.datasets[3].weight=2", "'data.train.datasets[3]' does not exist: data.train.datasets has 2 entries"),
    ("data.train.datasets=[]", "data.train.datasets must list at least one dataset"),
    ("data.train.datasets=[3]", "data.train.datasets[0] must be a dataset spec"),
    ("data.train.epoch_size=0", "data.train.epoch_size must be >= 1"),
    ("data.train.epoch_size=1.5", "data.train.epoch_size must be int"),
    ("data.train.limit=10", "data.train.limit is not read when the source is 'mixed'"),
    ("data.train.source=synthetic", "data.train.datasets is read only when the source is 'mixed'"),
    ("data.train.path[0]=x", "only data.train.datasets and data.val.datasets have entries to index"),
])
def test_bad_mixed_specs_name_the_key(override, fragment):
    with pytest.raises(ConfigError) as info:
        load_config(None, [*_MIXED, override])
    assert fragment in str(info.value)


def test_mixed_config_errors_name_the_file_and_val_takes_no_epoch_size(tmp_path):
    path = tmp_path / "mixed.yaml"
    path.write_text(textwrap.dedent("""
        data:
          train:
            source: mixed
            datasets:
              - {source: synthetic, kwargs: {num: 2}}
              - {source: synthetic, wieght: 2}
    """))
    with pytest.raises(ConfigError, match=r"mixed.yaml: unknown key 'data.train.datasets\[1\].wieght' "
                                          r"\(did you mean 'weight'\?\)"):
        load_config(path)
    with pytest.raises(ConfigError, match="data.val.epoch_size does not apply to evaluation"):
        load_config(None, ["data.val.source=mixed", "data.val.datasets=[{source: synthetic}]", "data.val.epoch_size=4"])


# ----------------------------------------------------------------------------- training

def _mixed_run(out, *extra):
    return load_config(None, [
        "model.name=solov2_tiny", "model.kwargs={min_size: 64, max_size: 64}", f"output_dir={out}",
        "data.train.source=mixed", "data.train.epoch_size=6",
        "data.train.datasets=[{source: synthetic, kwargs: {num: 3, seed: 0, size: [64, 48]}},"
        " {source: synthetic, kwargs: {num: 2, seed: 7, size: [64, 48]}, weight: 0.5}]",
        "solver.batch_size=2", "solver.epochs=2", "solver.milestones=[1]", "solver.warmup_iters=2",
        "solver.clip_grad_norm=10.0", "augment.scale_range=[0.9,1.1]", "augment.brightness=0.1",
        "train.progress=false", "train.log_every=1", "train.evaluate=false", "train.checkpoint_every_iters=1",
        *extra,
    ])


def test_interrupted_mixed_run_resumes_bit_exactly(tmp_path):
    full = train(_mixed_run(tmp_path / "full"))
    assert full["iteration"] == 6 and full["data_mixture"]["epoch_size"] == 6
    # Workers in the interrupted and resumed runs: they must draw the same mixture as the main process.
    first = train(_mixed_run(tmp_path / "cut", "data.num_workers=1", "train.stop_after_iters=4"))
    assert first["stopped_early"] and first["iteration"] == 4  # inside the second epoch
    resumed = train(_mixed_run(tmp_path / "cut", "data.num_workers=1"), resume=True)
    assert resumed["iteration"] == 6
    w_full = torch.load(tmp_path / "full" / "checkpoint_last.pt", weights_only=True)
    w_cut = torch.load(tmp_path / "cut" / "checkpoint_last.pt", weights_only=True)
    for key in w_full["model"]:
        assert torch.equal(w_full["model"][key], w_cut["model"][key]), key
    # The mixture is kept for a model card: in the checkpoint and beside the config.
    stored = json.loads((tmp_path / "cut" / "data_mixture.json").read_text())
    assert stored == w_cut["data_mixture"] == full["data_mixture"]
    assert [p["weight"] for p in stored["parts"]] == [1.0, 0.5] and [p["length"] for p in stored["parts"]] == [3, 2]
    changed = _mixed_run(tmp_path / "cut", "data.train.datasets[1].weight=2.0")
    with pytest.raises(CheckpointError, match="data mixture differs"):
        train(changed, resume=True)


class _RecordingMixture(MixedDataset):
    """Appends ``pid epoch`` to a file for every item served (DataLoader workers included)."""

    log = None

    def locate(self, index):
        with open(self.log, "a") as f:
            f.write(f"{os.getpid()} {self.epoch}\n")
        return super().locate(index)


def test_training_sets_the_mixtures_epoch_in_the_workers(tmp_path):
    mixed = _RecordingMixture([tiny_circles(3, seed=1), tiny_circles(3, seed=2)], [1.0, 1.0], 2, seed=0)
    mixed.log = str(tmp_path / "served.txt")
    train(_mixed_run(tmp_path / "run", "data.num_workers=1", "train.checkpoint_every_iters=0"), train_dataset=mixed)
    served = [line.split() for line in (tmp_path / "served.txt").read_text().splitlines()]
    in_workers = [int(epoch) for pid, epoch in served if int(pid) != os.getpid()]
    assert in_workers == [0, 0, 1, 1]  # one batch of 2 per epoch, each drawn from its epoch's mixture
