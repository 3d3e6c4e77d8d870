"""Medians over several `pomona bench --out` runs: the target ratios, forward alone, without localization, memory.

One `pomona bench` run times its rows one after the other, so on a noisy machine a single run's ratios can
be off by more than the effect measured; run the same command several times and read the medians:

    for k in 1 2 3; do pomona bench --models solov2_edge_p34_slim solov2_edge_p34_slim@320x240 \\
        --peers yolov8n-seg yolov8n-seg@320x240 --checkpoint solov2_edge_p34_slim=CKPT \\
        --memory 1280x720 --repeats 20 --out run$k.json; done
    python benchmarks/bench_ratios.py run1.json run2.json run3.json

For every target of ``pomona.bench`` (``TARGETS``, ``MEMORY_TARGETS``) whose two rows are in every run: the
per-run values and their median of peer / ours end to end, forward alone and end to end without the
model-independent localization stage (which every row includes), for runs that timed the rows taking turns
also the ratios of the rows' back-to-back medians, and for memory peer / ours of the peak while inferring.
Ratios > 1: ours is faster (smaller).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any, Dict, List


def _rows(path: Path) -> Dict[str, Dict[str, Any]]:
    try:
        result = json.loads(path.read_text())
        return {r["name"]: r for r in result["rows"] if not r.get("skipped")}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SystemExit(f"{path}: not a `pomona bench --out` file ({exc})")


def ratios(runs: List[Dict[str, Dict[str, Any]]]) -> List[Dict[str, Any]]:
    """One entry per target present in every run: its per-run values and medians."""
    from pomona.bench import MEMORY_TARGETS, TARGETS

    out = []
    for ours, peer, required, forward_required in TARGETS:
        if not all(ours in r and peer in r for r in runs):
            continue
        values: Dict[str, List[float]] = {"end to end": [], "forward": [], "end to end without localization": []}
        for r in runs:
            o, p = r[ours], r[peer]
            values["end to end"].append(p["total_ms"] / o["total_ms"])
            values["forward"].append(p["stages_ms"]["model"] / o["stages_ms"]["model"])
            values["end to end without localization"].append(
                (p["total_ms"] - p["stages_ms"]["localize"]) / (o["total_ms"] - o["stages_ms"]["localize"]))
        if all(r[n].get("sequential_stages_ms") for r in runs for n in (ours, peer)):
            # runs that also timed the rows taking turns: the rows' own back-to-back medians, for comparison
            total = lambda stages: sum(stages.get(k, 0.0) for k in ("preprocess", "model", "postprocess", "localize"))  # noqa: E731
            values["forward, rows back to back"] = [r[peer]["sequential_stages_ms"]["model"]
                                                    / r[ours]["sequential_stages_ms"]["model"] for r in runs]
            values["end to end, rows back to back"] = [total(r[peer]["sequential_stages_ms"])
                                                       / total(r[ours]["sequential_stages_ms"]) for r in runs]
        out.append({"ours": ours, "peer": peer, "required": {"end to end": required, "forward": forward_required},
                    "values": values, "median": {k: statistics.median(v) for k, v in values.items()}})
    for ours, peer, size in MEMORY_TARGETS:
        mems = [[(r.get(n) or {}).get("memory_mb", {}).get(size) or {} for n in (ours, peer)] for r in runs]
        if not all("inference_peak_mb" in m for pair in mems for m in pair):
            continue
        values = {f"peak memory at {size}": [p["inference_peak_mb"] / o["inference_peak_mb"] for o, p in mems]}
        out.append({"ours": ours, "peer": peer, "required": {f"peak memory at {size}": 1.0}, "values": values,
                    "median": {k: statistics.median(v) for k, v in values.items()},
                    "mb": {"ours": [o["inference_peak_mb"] for o, _ in mems], "peer": [p["inference_peak_mb"] for _, p in mems]}})
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="JSON files written by `pomona bench --out`")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args(argv)
    found = ratios([_rows(p) for p in args.runs])
    if args.json:
        print(json.dumps(found, indent=2))
        return 0
    if not found:
        print("no target has both its rows in every run", file=sys.stderr)
        return 1
    for entry in found:
        print(f"{entry['ours']} against {entry['peer']} ({len(args.runs)} runs; peer / ours):")
        for key, values in entry["values"].items():
            need = entry["required"].get(key)
            print(f"  {key:<33} median {entry['median'][key]:.3f}" + (f" (need {need:g})" if need else "")
                  + "   runs " + ", ".join(f"{v:.3f}" for v in values))
        if "mb" in entry:
            print(f"  {'':<33} MB ours " + ", ".join(f"{v:.0f}" for v in entry["mb"]["ours"])
                  + "; peer " + ", ".join(f"{v:.0f}" for v in entry["mb"]["peer"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
