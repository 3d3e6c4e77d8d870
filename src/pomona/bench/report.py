"""pomona's latency targets (:data:`~pomona.bench.common.TARGETS`) against the measured rows, and the text report."""

from __future__ import annotations

from typing import Any, Dict, List

from pomona.bench.common import MEMORY_TARGETS, PEAK_FRACTION_TARGET, TARGETS


def evaluate_targets(result: Dict[str, Any]) -> List[Dict[str, Any]]:
    """The targets against the measured rows: ratios, met or not, and by how much.

    The targets are the ones pomona sets itself (:data:`~pomona.bench.common.TARGETS`): the paper's
    model at least 3x faster than Mask R-CNN and no slower than YOLOv8s-seg, the built-in model no
    slower than YOLOv8n-seg (at the frame size and at 320x240), the edge design at <= 0.8x
    YOLOv8n-seg's end-to-end time and <= 1.0x its forward at 640x480 and 320x240, the edge design
    below YOLOv8n-seg's peak memory at 1280x720 (:data:`~pomona.bench.common.MEMORY_TARGETS`; the
    peak while inferring where measured, else the process's), and every pomona forward at >= 50 % of
    the matmul peak of its dtype. A target whose rows were not run is left out.
    """
    rows = {r["name"]: r for r in result["rows"] if not r.get("skipped")}
    out = []

    def verdict(target: str, ratio: float, required: float, **extra) -> Dict[str, Any]:
        return {"target": target, "ratio": ratio, "required": required, "met": ratio >= required,
                "shortfall": None if ratio >= required else required / ratio, **extra}

    for ours, peer, required, forward_required in TARGETS:
        if ours in rows and peer in rows:
            ratio = rows[peer]["total_ms"] / rows[ours]["total_ms"]
            forward = rows[peer]["stages_ms"]["model"] / rows[ours]["stages_ms"]["model"]
            # forward_ratio is weight-independent: the peers' post-processing depends on their weights
            out.append(verdict(f"{ours} at least {required:g}x faster than {peer} (end to end)", ratio, required,
                               forward_ratio=forward))
            if forward_required is not None:
                out.append(verdict(f"{ours} forward at least {forward_required:g}x as fast as {peer}'s", forward,
                                   forward_required))
    for ours, peer, size in MEMORY_TARGETS:
        mem = [(rows.get(name) or {}).get("memory_mb", {}).get(size) or {} for name in (ours, peer)]
        if all("peak_mb" in m for m in mem):
            key = "inference_peak_mb" if all("inference_peak_mb" in m for m in mem) else "peak_mb"
            # "below": the peer's peak over ours, required > 1
            ratio = mem[1][key] / mem[0][key]
            out.append({**verdict(f"{ours} peak memory at {size} below {peer}'s ({key[:-3].replace('_', ' ')})",
                                  ratio, 1.0), "met": ratio > 1.0, "ours_mb": mem[0][key], "peer_mb": mem[1][key],
                        "ours_backend": mem[0].get("backend"), "peer_backend": mem[1].get("backend")})
    for name, row in rows.items():
        if row["family"] != "pomona" or not row.get("gflops"):
            continue
        peak = result["matmul_peak_gflops"].get(row["dtype"])
        achieved = row["gflops"] / (row["stages_ms"]["model"] / 1e3)
        fraction = achieved / peak if peak else None
        out.append({"target": f"{name} forward at >= {PEAK_FRACTION_TARGET:.0%} of the {row['dtype']} matmul peak",
                    "ratio": fraction, "required": PEAK_FRACTION_TARGET,
                    "met": fraction is not None and fraction >= PEAK_FRACTION_TARGET,
                    "shortfall": None if fraction is None or fraction >= PEAK_FRACTION_TARGET
                    else PEAK_FRACTION_TARGET / fraction, "achieved_gflops": achieved})
    return out


def format_report(result: Dict[str, Any]) -> str:
    """The benchmark as plain-text tables."""
    frame = result["frame"]
    peaks = result["matmul_peak_gflops"]
    lines = [
        f"frame {frame['width']}x{frame['height']} RGB-D (synthetic, {frame['apples']} apples); networks take it at "
        f"that native size unless the name says @WxH; torch {result['torch']}, {result['threads']} threads; medians of {result['repeats']} "
        f"runs after {result['warmup']} warm-up; every model returns its top {result['detections']} instances",
        *([f"CPU: {result['cpu']}"] if result.get("cpu") else []),
        "matmul peak (2048^3): " + ", ".join(f"{k} {v:.0f} GFLOP/s" for k, v in peaks.items()),
        "",
        f"{'model':<26} {'path':<26} {'pre':>6} {'model':>8} {'post':>7} {'local':>6} {'total':>8} "
        f"{'dets':>4} {'params':>7} {'GFLOP':>6} {'GFLOP/s':>8} {'%peak':>6}",
    ]
    rows = result["rows"]
    for r in rows:
        if r.get("skipped"):
            lines.append(f"{r['name']:<26} skipped: {r['skipped']}")
            continue
        s = r["stages_ms"]
        achieved = r["gflops"] / (s["model"] / 1e3) if r.get("gflops") else None
        peak = peaks.get(r["dtype"])
        lines.append(
            f"{r['name'] + (' *' if r.get('weights') != 'random' else ''):<26} {r['path']:<26} {s['preprocess']:6.1f} {s['model']:8.1f} {s['postprocess']:7.1f} "
            f"{s['localize']:6.1f} {r['total_ms']:8.1f} {r['detections']:4d} {r['params'] / 1e6:6.2f}M "
            f"{r['gflops']:6.1f} {achieved:8.0f} {100 * achieved / peak if peak else float('nan'):5.0f}%")
    if any(r.get("weights", "random") != "random" for r in rows):
        lines.append("  * trained weights; the other rows have random weights")
    lines += ["", "weights per row:"]
    for r in (r for r in rows if not r.get("skipped")):
        lines.append(f"  {r['name']:<26} {r.get('weights', 'random')}"
                     # (a pomona row's weights name its checkpoint; a peer's file is in pomona's cache)
                     + (f", cached at {r['weights_file']}" if r.get("weights_file") and r.get("family") == "peer" else ""))
    lines += ["", "forward (ms) per path tried:"]
    for r in rows:
        if not r.get("skipped"):
            lines.append(f"  {r['name']:<26} " + ", ".join(f"{k} {v:.1f}" for k, v in r["forward_ms"].items())
                         + f" (best: {r['path']})")
            for label, reason in (r.get("path_errors") or {}).items():
                lines.append(f"  {'':<26}   {label} not run: {reason}")
    done = [r for r in rows if not r.get("skipped")]
    if done:
        lines += ["", "end-to-end latency ratios (column / row; > 1: the row is faster):"]
        lines.append(f"  {'':<26} " + " ".join(f"{'#' + str(i + 1):>6}" for i in range(len(done))))
        for i, a in enumerate(done):
            lines.append(f"  {'#' + str(i + 1) + ' ' + a['name']:<26} "
                         + " ".join(f"{b['total_ms'] / a['total_ms']:6.2f}" for b in done))
    lines += ["", "targets:"]
    for t in result["targets"]:
        verdict = "met" if t["met"] else (f"MISSED by {t['shortfall']:.3f}x" if t.get("shortfall") else "MISSED")
        extra = f"; forward alone {t['forward_ratio']:.3f}" if "forward_ratio" in t else ""
        lines.append(f"  {t['target']}: {t['ratio']:.3f} (need {t['required']:g}) -> {verdict}{extra}")
    profiled = [r for r in done if r.get("profile")]
    if profiled:
        lines += ["", "where the forward time goes (pomona models, PyTorch eager fast path; FLOPs of the unprepared network):"]
        for r in profiled:
            lines.append(f"  {r['name']}: " + ", ".join(
                f"{p['part']} {p['ms']:.1f} ms / {p['gflops']:.1f} GFLOP" for p in r["profile"]))
    trained = result.get("trained_edge")
    if trained:
        st = trained["stages_ms"]
        lines += ["", f"{trained['name']}, as deployed (score >= {trained['score_threshold']:.3f}, {trained['path']}): "
                      f"model {st['model']:.1f} ms, post-processing {st['postprocess']:.1f} ms for "
                      f"{trained['detections']} apples (median mask {trained['median_mask_px']:.0f} px)"]
    mem = [r for r in done if r.get("memory_mb")]
    if mem:
        lines += ["", "peak resident memory of a fresh process inferring on the leaner of the row's timed path and "
                      "PyTorch eager (MB; after import / after build / peak / peak while inferring; [each path's peak]):"]
        for r in mem:
            cells = []
            for size, m in r["memory_mb"].items():
                paths = ", ".join(f"{b} {v:.0f}" if isinstance(v, (int, float)) else f"{b}: {v}"
                                  for b, v in (m.get("paths") or {}).items())
                cells.append(f"{size}" + (f" on {m['backend']}" if m.get("backend") else "") + ": "
                             + (m["error"] if "error" in m else
                                f"{m['after_import_mb']:.0f} / {m['after_build_mb']:.0f} / {m['peak_mb']:.0f}"
                                + (f" / {m['inference_peak_mb']:.0f}" if "inference_peak_mb" in m else ""))
                             + (f" [{paths}]" if paths else ""))
            lines.append(f"  {r['name']:<26} " + "; ".join(cells))
    return "\n".join(lines)
