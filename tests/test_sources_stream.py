"""stream_predict / `pomona predict --source`: JSON Lines survive a failing source; --masks over a source."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pomona.cli import main
from pomona.data.frame import RGBDFrame
from pomona.errors import SourceError
from pomona.localize import LocalizeConfig, localize
from pomona.predict import ExternalMasks, JsonLinesWriter, stream_predict
from pomona.sources.base import FrameSource

sys.path.insert(0, str(Path(__file__).parent))
from test_localize import INTR, ray_trace  # noqa: E402

SPHERES = [((0.05, -0.02, 0.60), 0.035), ((-0.12, 0.06, 0.85), 0.040)]


def scene(timestamp):
    depth, masks = ray_trace(INTR, SPHERES)
    rgb = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    for m in masks:
        rgb[m] = (200, 30, 30)
    return RGBDFrame(rgb, depth, INTR, frame_id="f", timestamp=timestamp), masks


class FailingSource(FrameSource):
    """Two good frames, then a read error, as a recording cut short would give."""

    name = "failing"

    def _frames(self):
        for t in (1.0, 2.0):
            yield scene(t)[0]
        raise SourceError("cannot read the bag past frame 2", self.spec)


def test_records_written_before_a_source_error_are_kept(tmp_path):
    labels = np.zeros((INTR.height, INTR.width), np.uint16)
    for k, m in enumerate(scene(0)[1]):
        labels[m] = k + 1
    cv2.imwrite(str(tmp_path / "labels.png"), labels)

    class SameMasks(ExternalMasks):  # the label PNG's masks for every frame
        def masks_for(self, item):
            self._used_label_png = False
            return super().masks_for(item)

    out = tmp_path / "out.jsonl"
    with pytest.raises(SourceError, match="past frame 2"):
        with JsonLinesWriter(out) as writer:
            stream_predict(FailingSource("x.bag"), writer, external=SameMasks(tmp_path / "labels.png"),
                           config=LocalizeConfig(), progress=False)
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["timestamp"] for r in records] == [1.0, 2.0]
    frame, masks = scene(1.0)
    want = localize(masks, frame, None, LocalizeConfig())
    for r in records:
        assert r["model"] == "masks:labels.png" and r["num_apples"] == 2
        assert [a["picking_point"] for a in r["apples"]] == [pytest.approx(list(a.picking_point)) for a in want]


def test_cli_source_argument_errors(tmp_path, capsys):
    assert main(["predict", "--masks", "gt", "--source", str(tmp_path), "--jsonl", str(tmp_path / "o.jsonl")]) == 2
    assert "--masks gt" in capsys.readouterr().err
    assert main(["predict", "--masks", "gt", "--source", str(tmp_path)]) == 2
    assert "--jsonl" in capsys.readouterr().err
    assert main(["predict", "--masks", "gt", "--out", str(tmp_path)]) == 2
    assert "INPUT" in capsys.readouterr().err
