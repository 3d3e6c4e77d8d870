"""A contact sheet of synthetic scenes: colour | depth (colour map) | masks, one row per scene."""

from __future__ import annotations

import os
from typing import Sequence

import cv2
import numpy as np

from pomona.data.sample import Sample

__all__ = ["contact_sheet", "write_preview", "colorize_depth"]


def colorize_depth(depth: np.ndarray, near: float = 0.3, far: float = 3.5) -> np.ndarray:
    """``float32[H, W]`` metres -> ``uint8[H, W, 3]`` RGB (turbo, near = red; no depth = black)."""
    scaled = np.clip((far - depth) / (far - near), 0, 1)
    rgb = cv2.cvtColor(cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[depth <= 0] = 0
    return rgb


def _mask_overlay(sample: Sample) -> np.ndarray:
    """Visible masks in distinct colours over a dimmed image; next-row apples hatched grey,
    pickable apples outlined in white, occluded (< 50 % visible) in orange."""
    out = (sample.image.astype(np.float32) * 0.35).astype(np.uint8)
    inst = sample.instances
    rng = np.random.default_rng(0)
    for k in range(len(inst)):
        attrs = inst.attributes[k]
        mask = inst.masks[k]
        if attrs.get("background_row"):
            colour = np.array([150, 150, 150])
        else:
            colour = rng.integers(60, 256, 3)
        out[mask] = (0.35 * out[mask] + 0.65 * colour).astype(np.uint8)
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if attrs.get("pickable"):
            cv2.drawContours(out, contours, -1, (255, 255, 255), 1)
        elif attrs.get("visible_fraction", 1.0) < 0.5 and not attrs.get("background_row"):
            cv2.drawContours(out, contours, -1, (255, 140, 0), 1)
        if not attrs.get("background_row") and attrs.get("picking_point_px") is not None:
            u, v = (int(np.floor(x + 0.5)) for x in attrs["picking_point_px"])
            cv2.drawMarker(out, (u, v), (255, 255, 0) if attrs.get("picking_point_visible") else (255, 0, 0),
                           cv2.MARKER_CROSS, 6, 1)
    return out


def contact_sheet(samples: Sequence[Sample], tile_width: int = 426) -> np.ndarray:
    """``uint8[H, W, 3]`` RGB grid with one row per sample."""
    rows = []
    for sample in samples:
        tiles = [sample.image, colorize_depth(sample.depth) if sample.depth is not None else sample.image * 0,
                 _mask_overlay(sample)]
        scale = tile_width / sample.width
        size = (tile_width, int(round(sample.height * scale)))
        tiles = [cv2.resize(t, size, interpolation=cv2.INTER_AREA) for t in tiles]
        row = np.concatenate([np.pad(t, ((2, 2), (2, 2), (0, 0))) for t in tiles], axis=1)
        rows.append(row)
    if not rows:
        return np.zeros((16, 16, 3), np.uint8)
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    return np.concatenate(rows, axis=0)


def write_preview(path: "os.PathLike[str] | str", samples: Sequence[Sample], tile_width: int = 426) -> None:
    """Write :func:`contact_sheet` as a PNG (atomically)."""
    from pomona.utils.io import atomic_write_bytes

    sheet = contact_sheet(samples, tile_width)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if ok:
        atomic_write_bytes(path, buf.tobytes())
