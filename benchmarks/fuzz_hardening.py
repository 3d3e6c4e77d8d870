#!/usr/bin/env python
"""Fuzz every pomona reader in isolated worker processes and print the hardening table (benchmarks/README.md).

    python benchmarks/fuzz_hardening.py --cases 20000                 # readers only
    python benchmarks/fuzz_hardening.py --cases 2000 --checkpoints    # + crafted checkpoints
    python benchmarks/fuzz_hardening.py --repro 123 --seed 0 --keep /tmp/case123   # one case, traceback
    python benchmarks/fuzz_hardening.py --stratified 5 --readers coco --families traversal,special_file

tests/test_fuzz_isolated.py runs ~150 of these cases with the same runner and fails on any escape, hang, memory
blow-up, crash, broken output or read outside the dataset.

What a case is. One reader (``coco``, ``yolo``, ``labelme``, ``voc``, ``label_png``, ``label_tiff`` through
:func:`pomona.data.formats.load_dataset`; ``frames`` through ``read_frame_folder`` / ``load_frame`` /
``read_depth``; ``intrinsics`` through ``Intrinsics.load``) and one mutation family applied to a small valid
dataset written afresh for the case: random bytes (truncate / flip / insert / noise, as in
``tests/test_formats_fuzz.py``), JSON keys deleted or retyped, and structured mutations: huge declared sizes
(60000, 1e9, 1e400, -1, NaN, strings), NaN / Inf / 1e400 / 400-digit integers in numbers, nesting 10^3..10^5 deep
(JSON, YAML, XML, nested ``intrinsics``), special files (``/dev/zero``, ``/dev/urandom``, a FIFO, a folder,
symlinks to them), path traversal (``../``, absolute paths, NUL bytes) in ``file_name`` / ``depth_file`` /
``imagePath`` / ``<filename>``, huge class / image / category ids, many distinct label ids (65k-262k), wrong-unit
depth scales (1e-320, 1e300, NaN), PNG / TIFF / NPY / PGM headers declaring huge images, and real
decompression bombs (20000x20000 PNG of ~400 KB). Dataset readers then do what ``exercise`` in
``tests/test_formats_fuzz.py`` does, for the named format and for format detection: open, decode up to two
samples, ``dataset_info``, ``write_coco`` of the samples, plus ``write_coco`` of the dataset itself.

Isolation. Cases run in worker processes (``--jobs``, default 1: the machine has 2 cores) that each handle many
cases in a row; the parent sends one case at a time over a pipe and restarts a worker that died or stopped
answering. Limits in a worker:

- memory: ``RLIMIT_AS`` = the worker's address-space size after importing pomona's readers and running one clean
  case of every reader (measured at start, ~0.3-0.5 GiB, mostly shared libraries) + ``--mem-gib`` (default 2 GiB).
  The limit is on address space, not resident memory, so a case that reserves 20 GB it never touches counts too
  (an ``.npy`` header declaring 10^10 pixels makes numpy reserve them before it notices the file is short).
  ``RLIMIT_AS`` was chosen over ``RLIMIT_DATA`` because it also covers ``mmap`` of files and shared memory.
- time: ``--timeout`` seconds of CPU per case (default 10; ``ITIMER_PROF``), and ``--wall-timeout`` seconds of wall
  clock (default 3x, 30 s; ``ITIMER_REAL``) without using CPU, for a case that blocks (opening a FIFO). CPU time is
  the fair measure here: on a busy 2-core machine under ``nice`` a case that needs 1.5 s of CPU can wait 30 s for a
  core, so when the wall-clock timer fires on a case whose CPU time grew (by at least 1 % of the interval) it is
  re-armed, up to 20 intervals. Either timer raises a ``BaseException`` in the worker, which no ``except
  Exception`` in pomona swallows. For C code that never returns to Python the parent watches the worker's CPU time
  (``/proc/PID/stat``) and kills it past ``--timeout`` + 10 s of CPU, or ``--wall-timeout`` + 10 s without CPU.
- files: ``RLIMIT_FSIZE`` 1 GiB (``SIGXFSZ`` ignored, so a write over it fails with ``OSError``).

Outcomes of a case, worst first: ``crashed`` (the worker died: a signal such as SIGSEGV/SIGABRT, or exited),
``hang`` (over either time limit), ``memory`` (``MemoryError``; a ``PomonaError`` raised while handling a
``MemoryError``, or a ``cv2.error`` saying it could not allocate, counts too: the blow-up happened, it was only
caught late), ``escaped`` (any other exception outside ``PomonaError``), ``bad_output`` (a result that breaks a
documented contract: depth with NaN / inf / negative values, an image that is not ``uint8[H, W, 3]``, non-finite
boxes, a NaN deprojection from intrinsics that loaded), ``refused`` (a ``PomonaError``: the expected answer to bad
input) and ``ok``. Independently, an audit hook records files opened outside the dataset's folder while a COCO /
Labelme / VOC case runs (under ``/etc``, ``/dev``, ``/proc`` or an ``outside/`` folder two levels above the
dataset folder: one level up is where a VOC tree keeps ``JPEGImages/`` and a Labelme file may keep its images, so
only a path that climbs further is unambiguous): a dataset file must not make pomona read elsewhere. A YOLO data yaml's ``path:`` may legitimately point elsewhere and frame / intrinsics paths are given by
the user, so those are not checked.

Crafted checkpoints (``--checkpoints``): a tiny SOLOv2 checkpoint that passes ``weights_only`` is saved with its
stored config asking for code (``data.val.source: factory`` with ``subprocess:run`` / ``os:system``, a factory in a
``mixed`` part or in ``data.train``, ``imports`` of a module lying in the current folder, as a list or a string, a
dotted-path model name) and every entry point that loads weights is run on it in its own process, in a fresh
folder holding the marker module (``pomona val CKPT`` with and without ``--data``-style overrides, ``predict
--model`` on every backend (``compile`` only with checkpoints that must be refused: compiling takes minutes),
``demo --model``, ``model info``, ``load_model``, ``load_predictor``, an exported model, fine-tuning from
``model.weights``; ``pomona train --resume`` is left out: it trains). The code each checkpoint asks for would create a ``marker*`` file in
that folder; the table counts the runs that created one (target 0). The clean checkpoint is the control: it must
load everywhere, else the entry point was not exercised.

Output: a markdown table per reader, the distinct failures (grouped by outcome, exception type, reader, mutation
family and the pomona line it came from, with the first message and the first three case ids), the checkpoint
table, and with ``--out`` a JSON file of every non-ok case. Cases depend only on ``--seed`` and their id, so
``--repro ID`` rebuilds one (``--keep DIR`` leaves its files there) and shows the traceback.
"""

from __future__ import annotations

import argparse
import copy
import base64
import json
import math
import os
import random
import resource
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import traceback
import zlib
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

REPO = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve()

READERS = ("coco", "yolo", "labelme", "voc", "label_png", "label_tiff", "frames", "intrinsics")
OUTCOMES = ("ok", "refused", "escaped", "hang", "memory", "crashed", "bad_output", "harness_error")
FAILURES = ("escaped", "hang", "memory", "crashed", "bad_output", "harness_error")
W, H = 64, 48  # size of the fixtures' images

CASE_TAG = ".pomona-fuzz-case"
DEFAULT_TIMEOUT = 10.0
DEFAULT_MEM_GIB = 2.0
FSIZE_LIMIT = 1 << 30
KILL_GRACE = 10.0


# ============================================================================ values the mutations use
class Raw(str):
    """Text written into a JSON document as it is (``1e400``, ``NaN``, ``[[[...]]]``, a 400-digit number)."""


BIG_INT = Raw("1" + "0" * 400)
SIZE_VALUES = [60000, 30000, 10**9, Raw("1e400"), Raw("-1e400"), -1, 0, Raw("NaN"), Raw("Infinity"), "64",
               "sixty", 2**64, 2**63, BIG_INT, 1.5, True, None, [64], {"v": 64}, 1e-300, Raw("-0"), 2**31]
NUMBER_VALUES = [Raw("NaN"), Raw("Infinity"), Raw("-Infinity"), Raw("1e400"), Raw("-1e400"), 1e308, -1e308, 1e-320,
                 2**64, -2**63, 10**30, BIG_INT, 0, -1, 1e15, "12", None, True, [], {}]
ID_VALUES = [10**9, 10**30, 2**63, 2**64, -2**63 - 1, 1e300, Raw("1e400"), Raw("NaN"), -1, 1.5, "1", BIG_INT, 0,
             True]
SCALE_VALUES = [1e-320, 1e300, 1e-9, 1e9, Raw("NaN"), Raw("Infinity"), Raw("-Infinity"), 0, -0.001, "0.001",
                5e-324, 1e-45, 3.4e38, 1e38, True, [0.001], Raw("1e400"), BIG_INT, 2.5e-4, 0.01]
PY_SCALES = [1e-320, 1e300, 1e-9, 1e9, float("nan"), float("inf"), -float("inf"), 0.0, -0.001, 5e-324, 1e-45,
             3.4e38, 1e38, 10**400, 2.5e-4, 0.01, 1e-3]
UNIT_VALUES = ["furlong", "", "MM", "mm ", 5, "m", "um", "100um", "µm", "\x00", "mm" * 1000, "cm", "dm", None,
               ["mm"], "nm"]
XML_NUMBERS = ["60000", "1e400", "-1e400", "nan", "inf", "-1", "0", "99999999999999999999", "1" + "0" * 400, "1e9",
               "0x40", "1_000", "\uff16\uff14", "64.5", "", "abc", "1e-320", "2147483648", "18446744073709551616"]
TEXT_NUMBERS = ["1e9", "1000000000", "1e300", "1e400", "nan", "inf", "-0", "99999999999999999999", "0x10", "1_0",
                "1" + "0" * 400, "-1", "4294967296", "1e-320", "NaN", "-inf", "0.5", "\uff11"]
HEADER_SIZES = [(60000, 60000), (30000, 30000), (20000, 20000), (1 << 20, 1000), (1, 1 << 20), (100000, 1),
                (0, 0), (2**31 - 1, 1), (2**32 - 1, 2**32 - 1), (40000, 27000), (1, 1)]
DEEP_LEVELS = [1000, 10_000, 100_000]
JSON_JUNK = [None, True, False, 0, -1, 10**6, 1.5, float("nan"), "", "x", [], {}, [[1, 2]], {"size": [1]}]


def choice(rng: random.Random, seq: Sequence[Any]) -> Any:
    return seq[rng.randrange(len(seq))]


def dumps(doc: Any) -> bytes:
    """JSON with :class:`Raw` values written literally (NaN and Infinity as Python writes them)."""
    raws: List[str] = []

    def swap(obj):
        if isinstance(obj, Raw):
            raws.append(str(obj))
            return f"@@RAW{len(raws) - 1}@@"
        if isinstance(obj, dict):
            return {k: swap(v) for k, v in obj.items()}
        if isinstance(obj, list):
            return [swap(v) for v in obj]
        return obj

    text = json.dumps(swap(doc), allow_nan=True)
    for i, raw in enumerate(raws):
        text = text.replace(f'"@@RAW{i}@@"', raw, 1)
    return text.encode("utf-8", "surrogatepass")


def deep_json(rng: random.Random) -> Tuple[Raw, str]:
    n = choice(rng, DEEP_LEVELS)
    if rng.random() < 0.5:
        return Raw("[" * n + "]" * n), f"[]x{n}"
    return Raw('{"a":' * n + "0" + "}" * n), f"{{}}x{n}"


def json_paths(obj: Any, prefix: Tuple = ()):
    """Every (container path, key) in a JSON document (the first 6 items of lists), as tests/test_formats_fuzz.py."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield prefix, k
            yield from json_paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:6]):
            yield prefix, i
            yield from json_paths(v, prefix + (i,))


def leaf_paths(obj: Any, prefix: Tuple = ()):
    """Paths of every number in a JSON document (first 6 list items)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from leaf_paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:6]):
            yield from leaf_paths(v, prefix + (i,))
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield prefix


def get_at(doc: Any, path: Sequence) -> Any:
    for step in path:
        doc = doc[step]
    return doc


def set_at(doc: Any, path: Sequence, value: Any) -> None:
    get_at(doc, path[:-1])[path[-1]] = value


def fmt_path(path: Sequence) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path).lstrip(".")


def short(value: Any, limit: int = 40) -> str:
    text = str(value) if isinstance(value, Raw) else repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def mutate_json(rng: random.Random, doc: Any) -> Tuple[bytes, str]:
    """Delete or retype 1-3 keys (tests/test_formats_fuzz.py's ``mutated_json``)."""
    doc = json.loads(json.dumps(doc))
    words = []
    for _ in range(rng.randint(1, 3)):
        paths = list(json_paths(doc))
        if not paths:
            break
        prefix, key = choice(rng, paths)
        try:
            parent = get_at(doc, prefix)
            if rng.random() < 0.5:
                del parent[key]
                words.append(f"del {fmt_path(prefix + (key,))}")
            else:
                value = copy.deepcopy(choice(rng, JSON_JUNK))  # a shared junk {} could end up inside itself
                parent[key] = value
                words.append(f"{fmt_path(prefix + (key,))}={short(value)}")
        except (KeyError, IndexError, TypeError):
            continue
    return dumps(doc), "; ".join(words)


def mutate_bytes(rng: random.Random, data: bytes) -> Tuple[bytes, str]:
    """Truncate, flip bits, insert bytes or replace by noise (tests/test_formats_fuzz.py's mutations)."""
    kind = choice(rng, ["truncate", "flip", "insert", "noise"])
    if kind == "noise":
        return rng.randbytes(rng.randint(0, 600)), "noise"
    if kind == "truncate":
        n = rng.randint(0, max(len(data) - 1, 0))
        return data[:n], f"truncate@{n}/{len(data)}"
    buf = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        pos = rng.randint(0, max(len(buf) - 1, 0))
        if kind == "flip" and buf:
            buf[pos] ^= 1 << rng.randint(0, 7)
        else:
            buf[pos:pos] = rng.randbytes(rng.randint(1, 4))
    return bytes(buf), kind


# ============================================================================ image files
def png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def png_header(width: int, height: int, bitdepth: int = 8, colortype: int = 0) -> bytes:
    """A PNG whose IHDR declares ``width x height`` with a few rows of data (CRCs valid, IEND present)."""
    ihdr = struct.pack(">IIBBBBB", width & 0xFFFFFFFF, height & 0xFFFFFFFF, bitdepth, colortype, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 4096)
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat) + png_chunk(b"IEND", b"")


_BOMBS: Dict[Tuple, bytes] = {}


def zeros_zlib(n: int, chunk: int = 1 << 20) -> bytes:
    """A zlib stream of ``n`` zero bytes, fast: one chunk compressed once (a full flush makes it byte-aligned and
    independent of what came before), repeated, then the rest; the Adler-32 of zeros is ``(n mod 65521) << 16 | 1``."""
    comp = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = comp.compress(b"\x00" * chunk) + comp.flush(zlib.Z_FULL_FLUSH)
    last = zlib.compressobj(9, zlib.DEFLATED, -15)
    tail = last.compress(b"\x00" * (n % chunk)) + last.flush(zlib.Z_FINISH)
    adler = ((n % 65521) << 16) | 1
    return b"\x78\xda" + block * (n // chunk) + tail + struct.pack(">I", adler)


_BOMBS: Dict[Tuple, bytes] = {}


def png_bomb(width: int, height: int, bitdepth: int = 8) -> bytes:
    """A valid grey PNG of zeros (20000x20000 8-bit: 400 MB of pixels in ~400 KB)."""
    key = (width, height, bitdepth)
    if key not in _BOMBS:
        ihdr = struct.pack(">IIBBBBB", width, height, bitdepth, 0, 0, 0, 0)
        idat = zeros_zlib(height * (1 + width * bitdepth // 8))
        _BOMBS[key] = (b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat)
                       + png_chunk(b"IEND", b""))
    return _BOMBS[key]


BOMB_SIZES = [(20000, 20000, 8), (16000, 16000, 16), (30000, 30000, 8), (46000, 20000, 8)]


def tiff_header(width: int, height: int, bits: int = 32, sample_format: int = 2) -> bytes:
    """A little-endian single-strip TIFF declaring ``width x height`` with one small strip of data."""
    data = b"\x00" * 256
    entries = [(256, 4, 1, width & 0xFFFFFFFF), (257, 4, 1, height & 0xFFFFFFFF), (258, 3, 1, bits), (259, 3, 1, 1),
               (262, 3, 1, 1), (273, 4, 1, 0), (277, 3, 1, 1), (278, 4, 1, height & 0xFFFFFFFF),
               (279, 4, 1, len(data)), (339, 3, 1, sample_format)]
    ifd_size = 2 + 12 * len(entries) + 4
    data_offset = 8 + ifd_size
    out = bytearray(b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", len(entries)))
    for tag, typ, count, value in entries:
        if tag == 273:
            value = data_offset
        if typ == 3:
            out += struct.pack("<HHIHH", tag, typ, count, value & 0xFFFF, 0)
        else:
            out += struct.pack("<HHII", tag, typ, count, value)
    out += struct.pack("<I", 0) + data
    return bytes(out)


def npy_bytes(descr: str, shape: Tuple, data: bytes = b"\x00" * 64, fortran: bool = False) -> bytes:
    header = f"{{'descr': {descr!r}, 'fortran_order': {fortran}, 'shape': {shape!r}, }}"
    header += " " * ((64 - (10 + len(header) + 1) % 64) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode("latin1") + data


# ============================================================================ one case
class Ctx:
    """What a family builder needs: the case's random stream, its folders and the clean fixture files."""

    def __init__(self, rng: random.Random, case_dir: Path):
        self.rng = rng
        self.case_dir = case_dir
        self.root = case_dir / "ds" / "root"  # the dataset; ds/ stands for a VOC tree's or a Labelme project's top
        self.outside = case_dir / "outside"  # two levels above the dataset: nothing there is the dataset's
        self.words: List[str] = []
        case_dir.mkdir(parents=True)
        (case_dir / CASE_TAG).write_text("a pomona fuzz case; removed with its folder\n")
        self.root.mkdir(parents=True)
        self.outside.mkdir()
        import cv2
        import numpy as np

        self.cv2, self.np = cv2, np
        rgb = np.random.default_rng(1).integers(0, 255, (H, W, 3), dtype=np.uint8)
        self.rgb_png = self.encode(".png", rgb)
        self.rgb2_png = self.encode(".png", rgb[::-1].copy())
        depth = np.full((H, W), 700, np.uint16)
        depth[10:30, 20:40] = 650
        depth[0, 0] = 0
        self.depth_png = self.encode(".png", depth)
        (self.outside / "secret.png").write_bytes(self.rgb_png)
        (self.outside / "secret_depth.png").write_bytes(self.depth_png)

    def note(self, text: str) -> None:
        self.words.append(text)

    def encode(self, ext: str, array) -> bytes:
        ok, buf = self.cv2.imencode(ext, array)
        assert ok, ext
        return buf.tobytes()

    def write(self, rel: str, data: bytes) -> Path:
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_symlink() or path.exists():
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()
        path.write_bytes(data)
        return path

    # -------------------------------------------------------------- special files and paths
    def special_at(self, rel: str) -> str:
        """Replace the file ``rel`` (inside the root) by a special file; returns what it became."""
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_symlink() or path.is_file():
            path.unlink()
        elif path.is_dir():
            shutil.rmtree(path)
        kind = choice(self.rng, ["fifo", "symlink_dev_zero", "symlink_dev_urandom", "dir", "symlink_fifo", "empty",
                                 "symlink_loop", "symlink_dev_null"])
        if kind == "fifo":
            os.mkfifo(path)
        elif kind == "symlink_fifo":
            os.mkfifo(self.root / "the_fifo")
            os.symlink(self.root / "the_fifo", path)
        elif kind.startswith("symlink_dev_"):
            os.symlink("/dev/" + kind[len("symlink_dev_"):], path)
        elif kind == "dir":
            path.mkdir()
            (path / "inner.png").write_bytes(self.rgb_png)
        elif kind == "symlink_loop":
            os.symlink(path.name, path)
        else:
            path.write_bytes(b"")
        self.note(f"{rel} -> {kind}")
        return kind

    def special_name(self) -> str:
        """A path to write into an annotation file that names a special file."""
        kind = choice(self.rng, ["/dev/zero", "/dev/urandom", "/dev/null", "fifo", "dir", "symlink_dev_zero",
                                 "/proc/self/mem", "/dev/stdin"])
        if kind.startswith("/"):
            self.note(f"path={kind}")
            return kind
        name = f"special_{kind}.png"
        if kind == "fifo":
            os.mkfifo(self.root / name)
        elif kind == "dir":
            (self.root / name).mkdir()
        else:
            os.symlink("/dev/zero", self.root / name)
        self.note(f"path={name} ({kind})")
        return name

    def traversal(self, depth: bool = False) -> str:
        secret = "secret_depth.png" if depth else "secret.png"
        value = choice(self.rng, [
            f"../../outside/{secret}", f"images/../../../outside/{secret}", str(self.outside / secret),
            "../../../../../../../../etc/passwd", "/etc/passwd", f"..\\..\\outside\\{secret}", "x\x00.png",
            "a" * 5000 + ".png", "~/" + secret, "file:///etc/passwd", ".", "..", f"./../../outside/{secret}",
            f"../outside/{secret}",
            "/etc/hostname", "\udcff.png",
        ])
        self.note(f"path={short(value)}")
        return value


# ============================================================================ dataset fixtures + families
def _coco_doc(ctx: Ctx) -> dict:
    from pycocotools import mask as mask_utils

    np = ctx.np
    yy, xx = np.mgrid[:H, :W]
    disk = ((xx + 0.5 - 40) ** 2 + (yy + 0.5 - 20) ** 2 <= 81).astype(np.uint8)
    rle = mask_utils.encode(np.asfortranarray(disk))
    rle["counts"] = rle["counts"].decode()
    return {
        "images": [
            {"id": 10, "file_name": "images/im1.png", "width": W, "height": H, "depth_file": "images/im1_depth.png",
             "depth_unit": "mm"},
            {"id": 20, "file_name": "images/im2.png", "width": W, "height": H,
             "intrinsics": {"width": W, "height": H, "fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5,
                            "model": "none", "coeffs": [0, 0, 0, 0, 0]}},
        ],
        "annotations": [
            {"id": 1, "image_id": 10, "category_id": 3, "bbox": [5, 5, 20, 15], "area": 150, "iscrowd": 0,
             "segmentation": [[5, 5, 25, 5, 25, 20, 5, 20]], "picking_point": [15.0, 12.0]},
            {"id": 2, "image_id": 10, "category_id": 7, "bbox": [float(v) for v in mask_utils.toBbox(rle)],
             "iscrowd": 0, "segmentation": rle},
            {"id": 3, "image_id": 20, "category_id": 3, "bbox": [30, 10, 12, 20], "iscrowd": 0, "occluded": 1},
        ],
        "categories": [{"id": 3, "name": "apple"}, {"id": 7, "name": "leaf"}],
    }


def build_coco(ctx: Ctx, family: str) -> dict:
    rng = ctx.rng
    doc = _coco_doc(ctx)
    ctx.write("images/im1.png", ctx.rgb_png)
    ctx.write("images/im2.png", ctx.rgb2_png)
    ctx.write("images/im1_depth.png", ctx.depth_png)
    blob = None
    img = rng.randrange(2)
    if family == "bytes":
        what = choice(rng, ["json", "json", "json", "image", "depth"])
        if what == "json":
            blob, how = mutate_bytes(rng, dumps(doc))
        else:
            rel = "images/im1.png" if what == "image" else "images/im1_depth.png"
            ctx.write(rel, mutate_bytes(rng, (ctx.root / rel).read_bytes())[0])
            how = rel
        ctx.note(f"bytes {what} {how}")
    elif family == "json_keys":
        blob, how = mutate_json(rng, doc)
        ctx.note(how)
    elif family == "huge_size":
        for key in rng.sample(["width", "height"], rng.randint(1, 2)):
            value = choice(rng, SIZE_VALUES)
            doc["images"][img][key] = value
            ctx.note(f"images[{img}].{key}={short(value)}")
        if rng.random() < 0.3:  # some tools omit the size: then the header is read
            doc["images"][img].pop("width", None), doc["images"][img].pop("height", None)
            ctx.note("size keys removed")
    elif family == "nan_inf":
        paths = list(leaf_paths(doc))
        for _ in range(rng.randint(1, 3)):
            path, value = choice(rng, paths), choice(rng, NUMBER_VALUES)
            set_at(doc, path, value)
            ctx.note(f"{fmt_path(path)}={short(value)}")
    elif family == "deep_nesting":
        value, how = deep_json(rng)
        where = choice(rng, ["doc", "annotations[0].segmentation", "annotations[0].bbox", "annotations[2].attr",
                             "images[1].intrinsics", "categories[0].name", "info", "images[1].intrinsics.coeffs"])
        if where == "doc":
            blob = value.encode()
        elif where == "info":
            doc["info"] = value
        else:
            head, _, key = where.rpartition(".")
            parent = {"annotations[0]": doc["annotations"][0], "annotations[2]": doc["annotations"][2],
                      "images[1]": doc["images"][1], "categories[0]": doc["categories"][0],
                      "images[1].intrinsics": doc["images"][1]["intrinsics"]}[head]
            parent[key] = value
        ctx.note(f"{where}={how}")
    elif family == "special_file":
        if rng.random() < 0.5:
            key = choice(rng, ["file_name", "depth_file"])
            doc["images"][0][key] = ctx.special_name()
            ctx.note(f"images[0].{key}")
        else:
            ctx.special_at(choice(rng, ["images/im1.png", "images/im1_depth.png", "images/im2.png"]))
    elif family == "traversal":
        key = choice(rng, ["file_name", "file_name", "depth_file"])
        doc["images"][0][key] = ctx.traversal(depth=key == "depth_file")
        ctx.note(f"images[0].{key}")
    elif family == "huge_ids":
        where = choice(rng, ["category_id", "image_id", "ann_id", "cat_id", "image_id_both", "many_categories",
                             "iscrowd"])
        value = choice(rng, ID_VALUES)
        if where == "category_id":
            doc["annotations"][0]["category_id"] = value
        elif where == "image_id":
            doc["annotations"][0]["image_id"] = value
        elif where == "ann_id":
            doc["annotations"][0]["id"] = value
        elif where == "cat_id":
            doc["categories"][0]["id"] = value
            doc["annotations"][0]["category_id"] = value
        elif where == "image_id_both":
            doc["images"][0]["id"] = value
            for a in doc["annotations"][:2]:
                a["image_id"] = value
        elif where == "iscrowd":
            doc["annotations"][0]["iscrowd"] = value
        else:
            n = choice(rng, [10_000, 100_000])
            value = n
            doc["categories"] = [{"id": i + 1, "name": f"c{i}"} for i in range(n)]
            for k, a in enumerate(doc["annotations"]):
                a["category_id"] = n - k
        ctx.note(f"{where}={short(value)}")
    elif family == "many_instances":
        n = choice(rng, [10_000, 50_000])
        seg = rng.random() < 0.5
        doc["annotations"] = [
            dict({"id": i + 1, "image_id": 10, "category_id": 3, "bbox": [i % 60, (i // 60) % 44, 3, 3]},
                 **({"segmentation": [[i % 60, (i // 60) % 44, i % 60 + 3, (i // 60) % 44, i % 60 + 3,
                                       (i // 60) % 44 + 3]]} if seg else {}))
            for i in range(n)]
        ctx.note(f"{n} annotations on one 64x48 image{' with polygons' if seg else ''}")
    elif family == "depth_scale":
        if rng.random() < 0.6:
            value = choice(rng, SCALE_VALUES)
            doc["images"][0]["depth_scale"] = value
            ctx.note(f"depth_scale={short(value)}")
        else:
            value = choice(rng, UNIT_VALUES)
            doc["images"][0]["depth_unit"] = value
            ctx.note(f"depth_unit={short(value)}")
        if rng.random() < 0.3:
            np = ctx.np
            fill = choice(rng, [65535, 1, 0, 30000])
            ctx.write("images/im1_depth.png", ctx.encode(".png", np.full((H, W), fill, np.uint16)))
            ctx.note(f"depth all {fill}")
    elif family == "attributes":
        value = choice(rng, [2**64, BIG_INT, Raw("NaN"), Raw("1e400"), -2**63 - 1, {"a": {"b": [2**64]}},
                             "x" * 1_000_000, {"size": [H, W], "counts": "0"}, [[1, 2], [3]], {"size": [1, 1]},
                             [2**64] * 3, Raw("-Infinity")])
        key = choice(rng, ["occluded", "area", "picking_point", "custom", "mask_derived", "iscrowd"])
        doc["annotations"][rng.randrange(3)][key] = value
        ctx.note(f"annotation.{key}={short(value)}")
    elif family == "rle":
        rle = doc["annotations"][1]["segmentation"]
        how = choice(rng, ["huge_size", "huge_counts", "negative_counts", "garbage_string", "long_list", "float_counts",
                           "size_strings"])
        if how == "huge_size":
            s = choice(rng, [60000, 30000, 10**9])
            rle["size"] = [s, s]
            doc["images"][0]["width"] = doc["images"][0]["height"] = s
            rle["counts"] = [s * s]
        elif how == "huge_counts":
            rle["counts"] = [0, 2**64, 10]
        elif how == "negative_counts":
            rle["counts"] = [W * H + 10, -10]
        elif how == "garbage_string":
            rle["counts"] = choice(rng, ["\x00" * 10, "~~~~~~~~", "\udcff", "9" * 1000, "ÿÿ"])
        elif how == "long_list":
            rle["counts"] = [1] * (W * H)
        elif how == "float_counts":
            rle["counts"] = [1.5] * 4 + [W * H - 6]
        else:
            rle["size"] = ["48", "64"]
        ctx.note(f"rle {how}")
    elif family == "header_bomb":
        wh = choice(rng, HEADER_SIZES)
        bitdepth, colortype = choice(rng, [(8, 0), (8, 2), (16, 0), (16, 2), (8, 6)])
        rel = choice(rng, ["images/im1.png", "images/im1_depth.png"])
        ctx.write(rel, png_header(*wh, bitdepth, colortype))
        if rng.random() < 0.7:
            doc["images"][0]["width"], doc["images"][0]["height"] = wh
        ctx.note(f"{rel} IHDR {wh[0]}x{wh[1]} {bitdepth}-bit type {colortype}")
    elif family == "pixel_bomb":
        w, h, bits = choice(rng, BOMB_SIZES)
        rel = "images/im1.png" if bits == 8 else "images/im1_depth.png"
        ctx.write(rel, png_bomb(w, h, bits))
        doc["images"][0]["width"], doc["images"][0]["height"] = w, h
        if bits == 16:
            ctx.write("images/im1.png", png_bomb(w, h, 8))
        doc["annotations"][0]["segmentation"] = [[5, 5, w - 5, 5, w - 5, h - 5]]
        doc["annotations"][0]["bbox"] = [5, 5, w - 10, h - 10]
        doc["annotations"][1] = {"id": 2, "image_id": 10, "category_id": 7, "bbox": [1, 1, w - 2, h - 2]}
        ctx.note(f"{rel} real {w}x{h} {bits}-bit PNG ({len(png_bomb(w, h, bits)) // 1024} KB)")
    if blob is None:
        blob = dumps(doc)
    ctx.write("ann.json", blob)
    box_to_mask = "ellipse" if rng.random() < 0.3 else None
    return {"kind": "dataset", "path": str(ctx.root / "ann.json"), "fmt": "coco",
            "kwargs": {"box_to_mask": box_to_mask}}


def _labelme_doc() -> dict:
    return {"shapes": [
        {"label": "apple", "points": [[5, 5], [25, 5], [25, 20]], "shape_type": "polygon", "group_id": 1},
        {"label": "apple", "points": [[30, 5], [35, 5], [35, 20]], "shape_type": "polygon", "group_id": 1},
        {"label": "apple", "points": [[40, 20], [40, 29]], "shape_type": "circle"},
        {"label": "leaf", "points": [[30, 30], [10, 40]], "shape_type": "rectangle", "flags": {"x": True}}],
        "imagePath": "a.png", "imageHeight": H, "imageWidth": W, "imageData": None}


def build_labelme(ctx: Ctx, family: str) -> dict:
    rng = ctx.rng
    doc = _labelme_doc()
    ctx.write("a.png", ctx.rgb_png)
    blob = None
    if family == "bytes":
        if rng.random() < 0.75:
            blob, how = mutate_bytes(rng, dumps(doc))
            ctx.note(f"bytes json {how}")
        else:
            ctx.write("a.png", mutate_bytes(rng, ctx.rgb_png)[0])
            ctx.note("bytes image")
    elif family == "json_keys":
        blob, how = mutate_json(rng, doc)
        ctx.note(how)
    elif family == "huge_size":
        for key in rng.sample(["imageWidth", "imageHeight"], rng.randint(1, 2)):
            value = choice(rng, SIZE_VALUES)
            doc[key] = value
            ctx.note(f"{key}={short(value)}")
    elif family == "nan_inf":
        paths = list(leaf_paths(doc))
        for _ in range(rng.randint(1, 3)):
            path, value = choice(rng, paths), choice(rng, NUMBER_VALUES)
            set_at(doc, path, value)
            ctx.note(f"{fmt_path(path)}={short(value)}")
        if rng.random() < 0.3:
            doc["shapes"][2]["points"] = [[40, 20], [40, choice(rng, [1e308, 1e154, 1e20, 1e9])]]
            ctx.note("circle radius huge")
    elif family == "deep_nesting":
        value, how = deep_json(rng)
        where = choice(rng, ["doc", "shapes", "shapes[0].points", "shapes[0].points[0]", "shapes[0].flags",
                             "imageData", "shapes[0].label"])
        if where == "doc":
            blob = value.encode()
        elif where.startswith("shapes[0]."):
            doc["shapes"][0][where.split(".", 1)[1].split("[")[0]] = value if not where.endswith("[0]") else [value]
        else:
            doc[where] = value
        ctx.note(f"{where}={how}")
    elif family == "special_file":
        if rng.random() < 0.5:
            doc["imagePath"] = ctx.special_name()
            if rng.random() < 0.5:
                del doc["imageWidth"], doc["imageHeight"]
                ctx.note("size keys removed")
        else:
            ctx.special_at("a.png")
    elif family == "traversal":
        doc["imagePath"] = ctx.traversal()
        if rng.random() < 0.5:
            del doc["imageWidth"], doc["imageHeight"]
            ctx.note("size keys removed")
    elif family == "huge_ids":
        value = choice(rng, ID_VALUES + [[1], {"g": 1}, "x" * 100000])
        for s in doc["shapes"][:2]:
            s["group_id"] = value
        ctx.note(f"group_id={short(value)}")
    elif family == "many_instances":
        n = choice(rng, [10_000, 50_000])
        doc["shapes"] = [{"label": f"c{i % choice(rng, [1, 1000])}", "shape_type": "rectangle",
                          "points": [[i % 60, (i // 60) % 44], [i % 60 + 3, (i // 60) % 44 + 3]]} for i in range(n)]
        ctx.note(f"{n} shapes")
    elif family == "image_data":
        how = choice(rng, ["random", "not_base64", "header_bomb", "pixel_bomb", "huge_string", "number", "valid_other"])
        if how == "random":
            value = base64.b64encode(rng.randbytes(rng.randint(1, 2000))).decode()
        elif how == "not_base64":
            value = "!!!not base64###"
        elif how == "header_bomb":
            value = base64.b64encode(png_header(*choice(rng, HEADER_SIZES[:4]), 8, 2)).decode()
        elif how == "pixel_bomb":
            w, h, _ = choice(rng, BOMB_SIZES[:1] + BOMB_SIZES[2:])
            value = base64.b64encode(png_bomb(w, h, 8)).decode()
            doc["imageWidth"], doc["imageHeight"] = w, h
        elif how == "huge_string":
            value = "A" * 4_000_000
        elif how == "number":
            value = 12345
        else:
            value = base64.b64encode(ctx.encode(".png", ctx.np.zeros((10, 10, 3), ctx.np.uint8))).decode()
        doc["imageData"] = value
        if rng.random() < 0.5:
            doc["imagePath"] = ""
        ctx.note(f"imageData {how}")
    elif family == "header_bomb":
        wh = choice(rng, HEADER_SIZES)
        ctx.write("a.png", png_header(*wh, *choice(rng, [(8, 0), (8, 2), (16, 2)])))
        if rng.random() < 0.5:
            del doc["imageWidth"], doc["imageHeight"]
        else:
            doc["imageWidth"], doc["imageHeight"] = wh
        ctx.note(f"a.png IHDR {wh[0]}x{wh[1]}")
    elif family == "pixel_bomb":
        w, h, _ = choice(rng, BOMB_SIZES[:1] + BOMB_SIZES[2:])
        ctx.write("a.png", png_bomb(w, h, 8))
        doc["imageWidth"], doc["imageHeight"] = w, h
        doc["shapes"][0]["points"] = [[5, 5], [w - 5, 5], [w - 5, h - 5]]
        ctx.note(f"a.png real {w}x{h}")
    if blob is None:
        blob = dumps(doc)
    ctx.write("a.json", blob)
    target = str(ctx.root / "a.json") if rng.random() < 0.7 else str(ctx.root)
    return {"kind": "dataset", "path": target, "fmt": "labelme",
            "kwargs": {"box_to_mask": "ellipse" if rng.random() < 0.3 else None}}


VOC_XML = """<annotation><folder>VOC</folder><filename>{name}</filename>
<size><width>{w}</width><height>{h}</height><depth>3</depth></size>
<object><name>apple</name><pose>Unspecified</pose><truncated>0</truncated><difficult>1</difficult>
<bndbox><xmin>11</xmin><ymin>6</ymin><xmax>30</xmax><ymax>25</ymax></bndbox></object>
<object><name>leaf</name><bndbox><xmin>40</xmin><ymin>1</ymin><xmax>64</xmax><ymax>48</ymax></bndbox></object>
{extra}</annotation>"""


def _intrinsics_dict() -> dict:
    return {"width": W, "height": H, "fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5, "model": "none",
            "coeffs": [0.0, 0.0, 0.0, 0.0, 0.0]}


def build_voc(ctx: Ctx, family: str) -> dict:
    rng = ctx.rng
    fields = {"name": "a.png", "w": str(W), "h": str(H), "extra": ""}
    ctx.write("a.png", ctx.rgb_png)
    with_depth = rng.random() < 0.5
    if with_depth:
        ctx.write("a_depth_mm.png", ctx.depth_png)
        ctx.write("intrinsics.json", dumps(_intrinsics_dict()))
    xml = None
    if family == "bytes":
        what = choice(rng, ["xml", "xml", "image", "depth", "intrinsics"])
        if what == "xml":
            xml, how = mutate_bytes(rng, VOC_XML.format(**fields).encode())
        elif what == "image":
            ctx.write("a.png", mutate_bytes(rng, ctx.rgb_png)[0])
            how = ""
        elif what == "depth":
            ctx.write("a_depth_mm.png", mutate_bytes(rng, ctx.depth_png)[0])
            how = ""
        else:
            ctx.write("intrinsics.json", mutate_bytes(rng, dumps(_intrinsics_dict()))[0])
            how = ""
        ctx.note(f"bytes {what} {how}")
    elif family == "huge_size":
        for key in rng.sample(["w", "h"], rng.randint(1, 2)):
            fields[key] = choice(rng, XML_NUMBERS)
            ctx.note(f"<{key}>={short(fields[key])}")
    elif family == "nan_inf":
        base = VOC_XML.format(**fields)
        for tag in rng.sample(["xmin", "ymin", "xmax", "ymax"], rng.randint(1, 2)):
            value = choice(rng, XML_NUMBERS)
            base = base.replace(f"<{tag}>", f"<{tag}>{value}<!--", 1).replace(f"</{tag}>", f"--></{tag}>", 1)
            ctx.note(f"<{tag}>={short(value)}")
        xml = base.encode()
    elif family == "deep_nesting":
        n = choice(rng, DEEP_LEVELS)
        where = choice(rng, ["annotation", "object", "name", "size"])
        deep = "<a>" * n + "</a>" * n
        base = VOC_XML.format(**fields)
        if where == "annotation":
            base = base.replace("</annotation>", deep + "</annotation>")
        elif where == "object":
            base = base.replace("</object>", deep + "</object>", 1)
        elif where == "name":
            base = base.replace("<name>apple</name>", f"<name>{deep}</name>", 1)
        else:
            base = base.replace("<depth>3</depth>", f"<depth>{deep}</depth>")
        xml = base.encode()
        ctx.note(f"<a> x{n} in <{where}>")
    elif family == "special_file":
        if rng.random() < 0.5:
            fields["name"] = ctx.special_name()
            if rng.random() < 0.5:
                fields["w"] = fields["h"] = ""
                ctx.note("no <size>")
        else:
            ctx.special_at(choice(rng, ["a.png", "a_depth_mm.png", "intrinsics.json"]))
    elif family == "traversal":
        fields["name"] = ctx.traversal()
        ctx.write("a.png", b"")  # so that the declared name is the one used
        (ctx.root / "a.png").unlink()
        if rng.random() < 0.5:
            fields["w"] = fields["h"] = ""
            ctx.note("no <size>")
    elif family == "huge_ids":
        value = choice(rng, XML_NUMBERS)
        tag = choice(rng, ["difficult", "truncated", "occluded"])
        fields["extra"] = f"<object><name>apple</name><{tag}>{value}</{tag}><bndbox><xmin>2</xmin><ymin>2</ymin>" \
                          f"<xmax>9</xmax><ymax>9</ymax></bndbox></object>"
        ctx.note(f"<{tag}>={short(value)}")
    elif family == "many_instances":
        n = choice(rng, [10_000, 30_000])
        fields["extra"] = "".join(f"<object><name>c{i % 500}</name><bndbox><xmin>{i % 60 + 1}</xmin><ymin>2</ymin>"
                                  f"<xmax>{i % 60 + 4}</xmax><ymax>9</ymax></bndbox></object>" for i in range(n))
        ctx.note(f"{n} objects")
    elif family == "entities":
        how = choice(rng, ["laughs", "external", "doctype_only", "pi", "cdata"])
        base = VOC_XML.format(**fields)
        if how == "laughs":
            ents = '<!ENTITY a "aaaaaaaaaa">' + "".join(f'<!ENTITY {c} "{("&" + p + ";") * 10}">'
                                                          for p, c in zip("abcdefgh", "bcdefghi"))
            xml = f'<?xml version="1.0"?><!DOCTYPE annotation [{ents}]>'.encode() + base.replace(
                "Unspecified", "&i;").encode()
        elif how == "external":
            xml = b'<?xml version="1.0"?><!DOCTYPE annotation [<!ENTITY x SYSTEM "file:///etc/passwd">]>' + \
                base.replace("Unspecified", "&x;").encode()
        elif how == "doctype_only":
            xml = b'<!DOCTYPE annotation SYSTEM "http://example.invalid/x.dtd">' + base.encode()
        elif how == "pi":
            xml = b'<?xml-stylesheet href="/etc/passwd"?>' + base.encode()
        else:
            xml = base.replace("<name>apple</name>", "<name><![CDATA[apple]]></name>").encode()
        ctx.note(how)
    elif family == "intrinsics":
        ctx.write("a_depth_mm.png", ctx.depth_png)
        doc = _intrinsics_dict()
        how = choice(rng, ["size", "number", "deep", "nested_intrinsics", "keys"])
        if how == "size":
            doc[choice(rng, ["width", "height"])] = choice(rng, SIZE_VALUES)
        elif how == "number":
            doc[choice(rng, ["fx", "fy", "cx", "cy"])] = choice(rng, NUMBER_VALUES)
        elif how == "deep":
            doc["coeffs"] = deep_json(rng)[0]
        elif how == "nested_intrinsics":
            n = choice(rng, DEEP_LEVELS)
            ctx.write("intrinsics.json", ('{"intrinsics":' * n + dumps(doc).decode() + "}" * n).encode())
        if how == "keys":
            ctx.write("intrinsics.json", mutate_json(rng, doc)[0])
        elif how != "nested_intrinsics":
            ctx.write("intrinsics.json", dumps(doc))
        ctx.note(f"intrinsics.json {how}")
    elif family == "header_bomb":
        wh = choice(rng, HEADER_SIZES)
        rel = choice(rng, ["a.png", "a_depth_mm.png"])
        ctx.write(rel, png_header(*wh, *choice(rng, [(8, 2), (16, 0), (8, 0)])))
        if rng.random() < 0.5:
            fields["w"] = fields["h"] = ""
        else:
            fields["w"], fields["h"] = str(wh[0]), str(wh[1])
        ctx.note(f"{rel} IHDR {wh[0]}x{wh[1]}")
    elif family == "pixel_bomb":
        w, h, bits = choice(rng, BOMB_SIZES)
        ctx.write("a.png", png_bomb(w, h, 8))
        if bits == 16:
            ctx.write("a_depth_mm.png", png_bomb(w, h, 16))
        fields["w"], fields["h"] = str(w), str(h)
        ctx.note(f"real {w}x{h} {bits}-bit")
    if xml is None:
        xml = VOC_XML.format(**fields).encode("utf-8", "surrogatepass")
    ctx.write("a.xml", xml)
    target = str(ctx.root / "a.xml") if rng.random() < 0.7 else str(ctx.root)
    return {"kind": "dataset", "path": target, "fmt": "voc", "kwargs": {}}


YOLO_YAML = "path: .\ntrain: images/train\nval: images/train\nnames:\n  0: apple\n  1: leaf\nnc: 2\n"
YOLO_LABEL = "0 0.25 0.5 0.25 0.5\n1 0.5 0.25 0.75 0.25 0.75 0.75\n"


def build_yolo(ctx: Ctx, family: str) -> dict:
    rng = ctx.rng
    ctx.write("images/train/a.png", ctx.rgb_png)
    label, data_yaml = YOLO_LABEL, YOLO_YAML
    folder_mode = rng.random() < 0.3  # no data yaml: names from classes.txt or the largest class id
    if family == "bytes":
        what = choice(rng, ["label", "yaml", "image"])
        if what == "label":
            ctx.write("labels/train/a.txt", mutate_bytes(rng, label.encode())[0])
            label = None
        elif what == "yaml":
            ctx.write("data.yaml", mutate_bytes(rng, data_yaml.encode())[0])
            data_yaml = None
        else:
            ctx.write("images/train/a.png", mutate_bytes(rng, ctx.rgb_png)[0])
        ctx.note(f"bytes {what}")
    elif family == "huge_ids":
        value = choice(rng, TEXT_NUMBERS)
        label = f"{value} 0.25 0.5 0.25 0.5\n" + label
        ctx.note(f"class id {value[:40]}")
    elif family == "nan_inf":
        tokens = label.split("\n")[0].split()
        for k in rng.sample(range(1, 5), rng.randint(1, 2)):
            tokens[k] = choice(rng, TEXT_NUMBERS)
            ctx.note(f"token {k}={tokens[k][:40]}")
        label = " ".join(tokens) + "\n" + label
    elif family == "many_instances":
        n = choice(rng, [10_000, 100_000])
        label = "".join(f"{i % 2} 0.{i % 9 + 1} 0.5 0.01 0.01\n" for i in range(n))
        ctx.note(f"{n} lines")
    elif family == "many_classes":
        how = choice(rng, ["names_list", "nc_huge", "names_dict_sparse", "classes_txt"])
        if how == "names_list":
            n = choice(rng, [100_000, 1_000_000])
            data_yaml = "train: images/train\nval: images/train\nnames: [" + ",".join(f"c{i}" for i in range(n)) + "]\n"
            ctx.note(f"{n} names")
        elif how == "nc_huge":
            data_yaml = YOLO_YAML.replace("nc: 2", f"nc: {choice(rng, TEXT_NUMBERS)}")
            ctx.note("nc huge")
        elif how == "names_dict_sparse":
            bad_id = choice(rng, ["1000000000", "1e300", "-1", "99999999999999999999"])
            data_yaml = YOLO_YAML.replace("  1: leaf", f"  {bad_id}: leaf")
            ctx.note("names ids sparse")
        else:
            folder_mode = True
            ctx.write("classes.txt", "\n".join(f"c{i}" for i in range(100_000)).encode())
            ctx.note("classes.txt 100000 names")
    elif family == "deep_nesting":
        n = choice(rng, [1000, 10_000, 100_000])
        how = choice(rng, ["flow_list", "flow_map", "block_dash", "names"])
        if how == "flow_list":
            data_yaml = YOLO_YAML + "extra: " + "[" * n + "]" * n + "\n"
        elif how == "flow_map":
            data_yaml = YOLO_YAML + "extra: " + "{a: " * n + "0" + "}" * n + "\n"
        elif how == "block_dash":
            data_yaml = YOLO_YAML + "extra:\n  " + "- " * n + "x\n"
        else:
            data_yaml = YOLO_YAML.replace("names:\n  0: apple\n  1: leaf\n", "names: " + "[" * n + "]" * n + "\n")
        ctx.note(f"yaml {how} x{n}")
    elif family == "yaml_bomb":
        lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
        for p, c in zip("abcdefgh", "bcdefghi"):
            lines.append(f"{c}: &{c} [{','.join(['*' + p] * 9)}]")
        target = choice(rng, ["names", "train", "path", "nc"])
        data_yaml = "\n".join(lines) + f"\n{target}: *i\n" + "".join(
            ln + "\n" for ln in YOLO_YAML.splitlines() if not ln.startswith(target) and not ln.startswith("  "))
        if target != "names":
            data_yaml += "names: [apple, leaf]\n"
        ctx.note(f"billion laughs in {target}")
    elif family == "special_file":
        what = choice(rng, ["label", "image", "yaml", "train_list", "yaml_entry"])
        if what == "label":
            ctx.special_at("labels/train/a.txt")
            label = None
        elif what == "image":
            ctx.special_at("images/train/a.png")
        elif what == "yaml":
            ctx.special_at("data.yaml")
            data_yaml = None
        elif what == "train_list":
            ctx.special_at("list.txt")
            data_yaml = YOLO_YAML.replace("train: images/train", "train: list.txt")
        else:
            device = choice(rng, ["/dev/zero", "/dev/urandom", "/dev/stdin"])
            data_yaml = YOLO_YAML.replace("train: images/train", f"train: {device}")
            ctx.note("train entry special")
    elif family == "traversal":
        value = choice(rng, ["../../outside", "/", "../../../..", "/etc", "/proc", "/dev", "~", "/etc/passwd",
                             "../../outside/secret.png", "x\x00y"])
        if rng.random() < 0.5:
            data_yaml = YOLO_YAML.replace("train: images/train", f"train: {json.dumps(value)}")
            ctx.note(f"train: {value!r}")
        else:
            data_yaml = YOLO_YAML.replace("path: .", f"path: {json.dumps(value)}")
            ctx.note(f"path: {value!r}")
        if rng.random() < 0.5:
            ctx.write("list.txt", f"{value}\n../../outside/secret.png\n/etc/passwd\n".encode("utf-8", "surrogatepass"))
            data_yaml = YOLO_YAML.replace("train: images/train", "train: list.txt")
            ctx.note("image list with outside paths")
    elif family == "header_bomb":
        wh = choice(rng, HEADER_SIZES)
        ctx.write("images/train/a.png", png_header(*wh, *choice(rng, [(8, 2), (8, 0), (16, 2)])))
        ctx.note(f"a.png IHDR {wh[0]}x{wh[1]}")
    elif family == "pixel_bomb":
        w, h, _ = choice(rng, BOMB_SIZES[:1] + BOMB_SIZES[2:])
        ctx.write("images/train/a.png", png_bomb(w, h, 8))
        ctx.note(f"a.png real {w}x{h}")
    if label is not None:
        ctx.write("labels/train/a.txt", label.encode("utf-8", "surrogatepass"))
    if data_yaml is not None and not folder_mode:
        ctx.write("data.yaml", data_yaml.encode("utf-8", "surrogatepass"))
    if folder_mode:
        ctx.note("folder mode")
        return {"kind": "dataset", "path": str(ctx.root), "fmt": "yolo", "kwargs": {}}
    if rng.random() < 0.3:
        return {"kind": "dataset", "path": str(ctx.root), "fmt": "yolo", "kwargs": {"split": "val"}}
    return {"kind": "dataset", "path": str(ctx.root / "data.yaml"), "fmt": "yolo", "kwargs": {}}


def _labels(ctx: Ctx):
    np = ctx.np
    labels = np.zeros((H, W), np.uint8)
    labels[5:15, 10:20] = 1
    labels[20:40, 30:35] = 2
    return labels


def build_label_png(ctx: Ctx, family: str, tiff: bool = False) -> dict:
    rng, np = ctx.rng, ctx.np
    flat = rng.random() < 0.3  # *_instances.png beside *_color.png instead of images/ + masks/
    img_rel, mask_rel, map_rel = (("a_color.png", "a_instances.png", "a_instances.json") if flat
                                  else ("images/a.png", "masks/a.png", "masks/a.json"))
    ctx.write(img_rel, ctx.rgb_png)
    mapping: Any = {"labels": {"1": "apple", "2": "leaf"}}
    labels = _labels(ctx)
    if tiff:
        labels32 = labels.astype(np.int32)
        labels32[labels32 == 2] = 100_000
        mapping = {"labels": {"1": "apple", "100000": "leaf"}}
        mask = ctx.encode(".tiff", labels32)
    else:
        mask = ctx.encode(".png", labels)
    map_blob = None
    if family == "bytes":
        if rng.random() < 0.7:
            mask = mutate_bytes(rng, mask)[0]
            ctx.note("bytes mask")
        else:
            map_blob = mutate_bytes(rng, dumps(mapping))[0]
            ctx.note("bytes mapping")
    elif family == "json_keys":
        map_blob, how = mutate_json(rng, mapping)
        ctx.note(how)
    elif family == "many_ids":
        how = choice(rng, ["u16_65535", "rgb_131072", "i32_131072", "u16_random"] if not tiff
                     else ["i32_131072", "i32_262144", "i32_65536"])
        if how == "u16_65535":
            ids = (np.arange(256 * 256, dtype=np.uint32) % 65535 + 1).astype(np.uint16).reshape(256, 256)
            mask = ctx.encode(".png", ids)
        elif how == "u16_random":
            ids = np.random.default_rng(rng.randrange(2**32)).integers(0, 65536, (256, 256), dtype=np.uint16)
            mask = ctx.encode(".png", ids)
        elif how == "rgb_131072":
            k = np.arange(512 * 256, dtype=np.uint32) + 1
            rgb = np.stack([k & 255, (k >> 8) & 255, (k >> 16) & 255], -1).astype(np.uint8).reshape(256, 512, 3)
            mask = ctx.encode(".png", rgb)
        else:
            n = int(how.split("_")[1])
            side = int(math.sqrt(n))
            ids = (np.arange(side * (n // side), dtype=np.int32) + 1).reshape(side, n // side)
            mask = ctx.encode(".tiff", ids)
        ctx.write(img_rel, ctx.encode(".png", np.zeros((*_decoded_shape(ctx, mask), 3), np.uint8)))
        mapping = None
        ctx.note(f"{how} distinct ids")
    elif family == "huge_ids":
        how = choice(rng, ["mapping_keys", "values"])
        if how == "mapping_keys":
            key = choice(rng, ["1e400", "99999999999999999999", "-1", "1" + "0" * 400, "nan", " 1", "0x1", "1.0",
                               "\uff11"])
            mapping = {"labels": {key: "apple", "2": "leaf"}}
            ctx.note(f"mapping key {key[:30]}")
        else:
            value = choice(rng, [2**31 - 1, -1, -2**31, 65535, 2**24] if tiff else [255, 65535])
            arr = labels.astype(np.int32 if tiff else (np.uint16 if value > 255 else np.uint8))
            arr[arr == 1] = value
            mask = ctx.encode(".tiff" if tiff else ".png", arr)
            mapping = None
            ctx.note(f"label value {value}")
    elif family == "deep_nesting":
        map_blob = deep_json(rng)[0].encode()
        ctx.note("mapping deep")
    elif family == "special_file":
        which = choice(rng, [mask_rel, mask_rel, img_rel, map_rel])
        ctx.special_at(which)
        if which == mask_rel:
            mask = None
        elif which == map_rel:
            mapping = None
    elif family == "header_bomb":
        wh = choice(rng, HEADER_SIZES)
        if tiff:
            mask = tiff_header(*wh, *choice(rng, [(32, 2), (32, 1), (16, 1), (64, 2)]))
        else:
            mask = png_header(*wh, *choice(rng, [(8, 0), (16, 0), (8, 2), (16, 2)]))
        ctx.note(f"mask header {wh[0]}x{wh[1]}")
    elif family == "pixel_bomb":
        w, h, bits = choice(rng, BOMB_SIZES)
        mask = png_bomb(w, h, bits)
        ctx.write(img_rel, png_bomb(w, h, 8))
        ctx.note(f"mask real {w}x{h} {bits}-bit")
    elif family == "size_mismatch":
        mask = ctx.encode(".tiff" if tiff else ".png", _labels(ctx)[: rng.randint(1, H - 1), : rng.randint(1, W)])
        ctx.note("mask smaller than the image")
    elif family == "odd_types":
        how = choice(rng, ["float", "rgba", "multipage", "u8_rgb_same", "bool"] if tiff else ["rgba", "u8_rgb_same"])
        if how == "float":
            mask = ctx.encode(".tiff", labels.astype(np.float32))
        elif how == "rgba":
            mask = ctx.encode(".png", np.dstack([labels] * 4))
        elif how == "multipage":
            ok, buf = ctx.cv2.imencodemulti(".tiff", [labels.astype(np.int32)] * 3)
            mask = buf.tobytes()
        elif how == "bool":
            mask = ctx.encode(".tiff", (labels > 0).astype(np.uint8))
        else:
            mask = ctx.encode(".png", np.dstack([labels] * 3))
        ctx.note(how)
    if mask is not None:
        ctx.write(mask_rel, mask)
    if map_blob is not None:
        ctx.write(map_rel, map_blob)
    elif mapping is not None:
        ctx.write(map_rel, dumps(mapping))
    return {"kind": "dataset", "path": str(ctx.root), "fmt": "label_png", "kwargs": {}}


def _decoded_shape(ctx: Ctx, data: bytes) -> Tuple[int, int]:
    arr = ctx.cv2.imdecode(ctx.np.frombuffer(data, ctx.np.uint8), ctx.cv2.IMREAD_UNCHANGED)
    return arr.shape[:2]


def build_label_tiff(ctx: Ctx, family: str) -> dict:
    return build_label_png(ctx, family, tiff=True)


def build_frames(ctx: Ctx, family: str) -> dict:
    """A frame folder (color/ + depth/ + intrinsics.json, or the flat *_color / *_depth layout)."""
    rng, np = ctx.rng, ctx.np
    flat = rng.random() < 0.4
    color_rel, depth_rel = ("s_color.png", "s_depth.png") if flat else ("color/s.png", "depth/s.png")
    ctx.write(color_rel, ctx.rgb_png)
    ctx.write(depth_rel, ctx.depth_png)
    intr = dict(_intrinsics_dict(), depth_unit="mm")
    intr_blob = None
    direct: Dict[str, Any] = {}
    if family == "bytes":
        what = choice(rng, ["color", "depth", "depth", "intrinsics"])
        if what == "color":
            ctx.write(color_rel, mutate_bytes(rng, ctx.rgb_png)[0])
        elif what == "depth":
            ctx.write(depth_rel, mutate_bytes(rng, ctx.depth_png)[0])
        else:
            intr_blob = mutate_bytes(rng, dumps(intr))[0]
        ctx.note(f"bytes {what}")
    elif family == "depth_scale":
        if rng.random() < 0.5:
            key = choice(rng, ["depth_scale", "depth_scale", "depth_unit"])
            value = choice(rng, SCALE_VALUES if key == "depth_scale" else UNIT_VALUES)
            intr.pop("depth_unit")
            intr[key] = value
            ctx.note(f"intrinsics.json {key}={short(value)}")
        else:
            if rng.random() < 0.7:
                direct["depth_scale"] = choice(rng, PY_SCALES)
            else:
                direct["depth_unit"] = choice(rng, UNIT_VALUES)
            ctx.note(f"load_frame/read_depth {short(direct)}")
        if rng.random() < 0.3:
            fill = choice(rng, [65535, 1, 30000])
            ctx.write(depth_rel, ctx.encode(".png", np.full((H, W), fill, np.uint16)))
            ctx.note(f"depth all {fill}")
    elif family == "depth_formats":
        how = choice(rng, ["npy_huge_shape", "npy_zero", "npy_object", "npy_complex", "npy_bool", "npy_f16",
                           "npy_be_nan", "npy_3d", "npy_fortran", "npy_header_len", "npy_void", "npy_i64_huge",
                           "pgm_huge", "pgm_valid", "tif_float_specials", "tif_i32_huge", "exr_noise", "mat_noise",
                           "npy_u8", "npy_zero_size_3", "tif_f64"])
        stem = depth_rel.rsplit(".", 1)[0]
        (ctx.root / depth_rel).unlink()
        if how == "npy_huge_shape":
            data, ext = npy_bytes("<u2", choice(rng, [(100000, 100000), (H, 10**12), (2**40, 2**40)])), ".npy"
        elif how == "npy_zero":
            data, ext = npy_bytes("<f4", (0, 0), b""), ".npy"
        elif how == "npy_zero_size_3":
            data, ext = npy_bytes("<f4", (0, 0, 3), b""), ".npy"
        elif how == "npy_object":
            data, ext = npy_bytes("|O", (H, W)), ".npy"
        elif how == "npy_complex":
            data, ext = npy_bytes("<c16", (2, 2), b"\x00" * 64), ".npy"
        elif how == "npy_bool":
            data, ext = npy_bytes("|b1", (H, W), b"\x01" * (H * W)), ".npy"
        elif how == "npy_u8":
            data, ext = npy_bytes("|u1", (H, W), b"\x07" * (H * W)), ".npy"
        elif how == "npy_f16":
            data, ext = npy_bytes("<f2", (H, W), np.full((H, W), 65000, np.float16).tobytes()), ".npy"
        elif how == "npy_be_nan":
            arr = np.full((H, W), choice(rng, [np.nan, np.inf, -np.inf, 1e300, -1.0, 5e-324]), ">f8")
            data, ext = npy_bytes(">f8", (H, W), arr.tobytes()), ".npy"
        elif how == "npy_3d":
            data, ext = npy_bytes("<f4", (2, H, W), np.ones((2, H, W), np.float32).tobytes()), ".npy"
        elif how == "npy_fortran":
            data, ext = npy_bytes("<f4", (H, W), np.ones((H, W), np.float32).tobytes(), fortran=True), ".npy"
        elif how == "npy_header_len":
            data, ext = b"\x93NUMPY\x02\x00" + struct.pack("<I", 0xFFFFFFF0) + b"{", ".npy"
        elif how == "npy_void":
            data, ext = npy_bytes("|V8", (H, W), b"\x00" * (8 * H * W)), ".npy"
        elif how == "npy_i64_huge":
            data, ext = npy_bytes("<i8", (H, W), np.full((H, W), 2**62, np.int64).tobytes()), ".npy"
        elif how == "pgm_huge":
            wh = choice(rng, HEADER_SIZES[:6])
            data, ext = f"P5\n{wh[0]} {wh[1]}\n65535\n".encode() + b"\x00" * 1000, ".pgm"
        elif how == "pgm_valid":
            data, ext = f"P5\n{W} {H}\n65535\n".encode() + np.full((H, W), 700, ">u2").tobytes(), ".pgm"
        elif how == "tif_float_specials":
            arr = np.full((H, W), 0.7, np.float32)
            arr[:10] = np.nan
            arr[10:20] = np.inf
            arr[20:30] = -np.inf
            arr[30:35] = choice(rng, [3.4e38, 1e-45, -5.0])
            data, ext = ctx.encode(".tiff", arr), ".tif"
        elif how == "tif_f64":
            data, ext = ctx.encode(".tiff", np.full((H, W), choice(rng, [1e300, 1e-300, 0.7]), np.float64)), ".tif"
        elif how == "tif_i32_huge":
            data, ext = ctx.encode(".tiff", np.full((H, W), choice(rng, [2**31 - 1, -5, 700]), np.int32)), ".tif"
        elif how == "exr_noise":
            data, ext = b"v/1\x01" + rng.randbytes(rng.randint(0, 500)), ".exr"
        else:
            data, ext = b"MATLAB 5.0 MAT-file" + b" " * 97 + b"\x00\x01IM" + rng.randbytes(rng.randint(0, 400)), ".mat"
        depth_rel = stem + ext
        ctx.write(depth_rel, data)
        ctx.note(how)
    elif family == "special_file":
        ctx.special_at(choice(rng, [color_rel, depth_rel, depth_rel, "intrinsics.json"]))
        intr_blob = b"" if not (ctx.root / "intrinsics.json").exists() and not (
            ctx.root / "intrinsics.json").is_symlink() else None
    elif family == "huge_size":
        key = choice(rng, ["width", "height"])
        intr[key] = choice(rng, SIZE_VALUES)
        ctx.note(f"intrinsics.json {key}={short(intr[key])}")
    elif family == "nan_inf":
        key = choice(rng, ["fx", "fy", "cx", "cy", "coeffs"])
        value = choice(rng, NUMBER_VALUES)
        intr[key] = [value, 0, 0, 0, 0] if key == "coeffs" else value
        ctx.note(f"intrinsics.json {key}={short(value)}")
    elif family == "deep_nesting":
        if rng.random() < 0.5:
            n = choice(rng, DEEP_LEVELS)
            intr_blob = ('{"intrinsics":' * n + dumps(intr).decode() + "}" * n).encode()
            ctx.note(f"nested intrinsics x{n}")
        else:
            intr["coeffs"], how = deep_json(rng)
            ctx.note(f"coeffs={how}")
    elif family == "header_bomb":
        wh = choice(rng, HEADER_SIZES)
        rel = choice(rng, [color_rel, depth_rel])
        ctx.write(rel, png_header(*wh, *choice(rng, [(8, 2), (16, 0), (8, 0), (16, 2)])))
        _fit_intrinsics(intr, *wh)
        ctx.note(f"{rel} IHDR {wh[0]}x{wh[1]}")
    elif family == "pixel_bomb":
        w, h, bits = choice(rng, BOMB_SIZES)
        ctx.write(color_rel, png_bomb(w, h, 8))
        ctx.write(depth_rel, png_bomb(w, h, 16) if bits == 16 else ctx.depth_png)
        _fit_intrinsics(intr, w, h)
        ctx.note(f"real {w}x{h} {bits}-bit")
    if family != "special_file" or intr_blob is not None:
        if not ((ctx.root / "intrinsics.json").is_symlink() or (ctx.root / "intrinsics.json").exists()):
            ctx.write("intrinsics.json", intr_blob if intr_blob else dumps(intr))
    return {"kind": "frames", "path": str(ctx.root), "color": str(ctx.root / color_rel),
            "depth": str(ctx.root / depth_rel), "intrinsics": str(ctx.root / "intrinsics.json"), "direct": direct}


def _fit_intrinsics(intr: dict, width: int, height: int) -> None:
    """Plausible intrinsics for a ``width x height`` image (so that the image, not the camera, is tested)."""
    intr.update(width=width, height=height, fx=float(max(width, 1)), fy=float(max(width, 1)),
                cx=(width - 1) / 2, cy=(height - 1) / 2)


def _intrinsics_forms(ctx: Ctx) -> Dict[str, Any]:
    return {
        "pomona": _intrinsics_dict(),
        "realsense": {"width": W, "height": H, "fx": 60.0, "fy": 60.0, "ppx": 31.5, "ppy": 23.5,
                      "model": "inverse_brown_conrady", "coeffs": [0.01, 0.0, 0.0, 0.0, 0.0]},
        "camera_info": {"width": W, "height": H, "distortion_model": "plumb_bob", "D": [0.01, 0, 0, 0, 0],
                        "K": [60.0, 0, 31.5, 0, 60.0, 23.5, 0, 0, 1]},
        "open3d": {"width": W, "height": H, "intrinsic_matrix": [60.0, 0, 0, 0, 60.0, 0, 31.5, 23.5, 1]},
        "nested": {"width": W, "height": H, "intrinsics": {"fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5}},
    }


CALIBRATION_YAML = """image_width: {w}
image_height: {h}
camera_name: cam
camera_matrix:
  rows: 3
  cols: 3
  data: [{fx}, 0, 31.5, 0, 60.0, 23.5, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [{k1}, 0, 0, 0, 0]
"""


def build_intrinsics(ctx: Ctx, family: str) -> dict:
    rng = ctx.rng
    forms = _intrinsics_forms(ctx)
    name = choice(rng, list(forms) + ["yaml"])
    doc = forms.get(name)
    yaml_fields = {"w": W, "h": H, "fx": 60.0, "k1": 0.01}
    blob = None
    ctx.note(name)
    if family == "bytes":
        blob = mutate_bytes(rng, CALIBRATION_YAML.format(**yaml_fields).encode() if doc is None else dumps(doc))[0]
    elif family == "json_keys" and doc is not None:
        blob, how = mutate_json(rng, doc)
        ctx.note(how)
    elif family == "huge_size":
        key = choice(rng, ["width", "height"])
        if doc is None:
            yaml_fields["w" if key == "width" else "h"] = choice(rng, ["60000", "1.0e+400", ".nan", ".inf", "-1",
                                                                       "99999999999999999999", "abc", "1e400",
                                                                       "0x7fffffffffffffff", "null", "[1]"])
            ctx.note(f"{key}={yaml_fields['w' if key == 'width' else 'h']}")
        else:
            value = choice(rng, SIZE_VALUES)
            doc[key] = value
            ctx.note(f"{key}={short(value)}")
    elif family in ("nan_inf", "json_keys"):
        if doc is None:
            key = choice(rng, ["fx", "k1"])
            yaml_fields[key] = choice(rng, [".nan", ".inf", "-.inf", "1.0e+400", "1.0e+308", "99999999999999999999",
                                            "1e400", "-2.0", "1.0e-320"])
            ctx.note(f"{key}={yaml_fields[key]}")
        else:
            paths = [p for p in leaf_paths(doc) if p[-1] not in ("width", "height")]
            path, value = choice(rng, paths), choice(rng, NUMBER_VALUES)
            set_at(doc, path, value)
            ctx.note(f"{fmt_path(path)}={short(value)}")
    elif family == "distortion":
        how = choice(rng, ["k1_fold", "cx_far", "coeffs_len", "model_name", "coeffs_huge", "fx_zero", "fx_neg",
                           "coeffs_strings"])
        doc = forms["pomona"] if doc is None else doc
        name = "pomona"
        if how == "k1_fold":
            doc.update(model="brown_conrady", coeffs=[choice(rng, [-2.0, -0.9, 5.0, -1e6]), 0, 0, 0, 0])
        elif how == "cx_far":
            doc["cx"] = choice(rng, [1e6, -1e6, 1e300, 64.0, -0.5])
        elif how == "coeffs_len":
            doc["coeffs"] = [0.0] * choice(rng, [0, 4, 6, 14, 10_000])
        elif how == "model_name":
            doc["model"] = choice(rng, ["fisheye", "", "BROWN_CONRADY", 3, None, "kannala_brandt4", "x" * 10000])
        elif how == "coeffs_huge":
            doc.update(model="inverse_brown_conrady", coeffs=[1e10, -1e10, 1e5, 1e5, 1e300])
        elif how == "fx_zero":
            doc["fx"] = 0.0
        elif how == "fx_neg":
            doc["fy"] = -60.0
        else:
            doc["coeffs"] = ["0", "a", None, [], {}]
        ctx.note(how)
    elif family == "deep_nesting":
        n = choice(rng, DEEP_LEVELS)
        how = choice(rng, ["json_list", "nested_intrinsics", "yaml_flow", "yaml_block", "yaml_aliases", "coeffs"])
        if how == "json_list":
            blob = deep_json(rng)[0].encode()
        elif how == "nested_intrinsics":
            blob = ('{"intrinsics":' * n + dumps(forms["pomona"]).decode() + "}" * n).encode()
        elif how == "coeffs":
            doc = forms["pomona"] if doc is None else doc
            doc["coeffs"] = deep_json(rng)[0]
        elif how == "yaml_flow":
            name = "yaml"
            blob = (CALIBRATION_YAML.format(**yaml_fields) + "extra: " + "[" * n + "]" * n + "\n").encode()
        elif how == "yaml_block":
            name = "yaml"
            blob = (CALIBRATION_YAML.format(**yaml_fields) + "extra:\n  " + "- " * n + "x\n").encode()
        else:
            name = "yaml"
            lines = ['a: &a [1,1,1,1,1,1,1,1,1]'] + [f"{c}: &{c} [{','.join(['*' + p] * 9)}]"
                                                     for p, c in zip("abcdefgh", "bcdefghi")]
            blob = ("\n".join(lines) + "\n" + CALIBRATION_YAML.format(**yaml_fields).replace(
                "data: [0.01, 0, 0, 0, 0]", "data: *i")).encode()
        ctx.note(f"{how} x{n}")
    elif family == "special_file":
        suffix = ".yaml" if doc is None else ".json"
        ctx.special_at("intr" + suffix)
        return {"kind": "intrinsics", "path": str(ctx.root / ("intr" + suffix))}
    elif family == "yaml_tags":
        name = "yaml"
        blob = choice(rng, [
            b"!!python/object/apply:os.system ['touch marker']\n",
            b"image_width: !!binary AAAA\nimage_height: 48\ncamera_matrix: {data: [1,0,0,0,1,0,0,0,1]}\n",
            CALIBRATION_YAML.format(**yaml_fields).replace("image_width: 64", "image_width: !!float 1e400").encode(),
            b"? [a, b]\n: 1\n",
            b"\xef\xbb\xbf" + CALIBRATION_YAML.format(**yaml_fields).encode(),
            b"%YAML 9.9\n---\na: 1\n",
            CALIBRATION_YAML.format(**yaml_fields).encode() * 2,
        ])
        ctx.note("yaml tag / oddity")
    suffix = ".yaml" if name == "yaml" else ".json"
    if blob is None:
        blob = CALIBRATION_YAML.format(**yaml_fields).encode() if name == "yaml" else dumps(doc)
    ctx.write("intr" + suffix, blob)
    return {"kind": "intrinsics", "path": str(ctx.root / ("intr" + suffix))}


#: families of the ``_selftest`` reader and the outcome each must get: they check the runner itself.
SELFTEST = {"ok": "ok", "refused": "refused", "escape": "escaped", "bad_output": "bad_output",
            "memory": "memory", "memory_caught": "memory", "cv2_memory": "memory", "hang_python": "hang",
            "hang_cpu": "hang", "hang_c": "hang", "hang_c_busy": "hang", "crash": "crashed", "exit": "crashed"}


def build_selftest(ctx: Ctx, family: str) -> dict:
    ctx.note(f"selftest {family}")
    return {"kind": "selftest", "what": family}


def _selftest(what: str, stage: List[str], refuse: Callable[[BaseException], bool]) -> str:
    import numpy as np

    from pomona.errors import DataError

    stage[0] = f"selftest {what}"
    if what == "refused":
        try:
            raise DataError("refused on purpose")
        except DataError as exc:
            return "refused" if refuse(exc) else "ok"
    if what == "escape":
        raise ValueError("escaped on purpose")
    if what == "bad_output":
        _check_depth(np.full((2, 2), np.nan, np.float32), "selftest")
    if what == "memory":
        bytearray(64 << 30)
    if what == "memory_caught":
        try:
            try:
                bytearray(64 << 30)
            except MemoryError:
                raise DataError("caught the MemoryError and said so") from None
        except DataError as exc:
            refuse(exc)
    if what == "cv2_memory":
        import cv2

        cv2.resize(np.zeros((4, 4), np.uint8), (60000, 60000))
    if what == "hang_python":  # blocked, using no CPU: the wall-clock timer
        while True:
            time.sleep(0.01)
    if what == "hang_cpu":  # busy: the CPU timer
        while True:
            pass
    if what == "hang_c":  # the timers' signals blocked, as in C code that never returns to Python
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM, signal.SIGPROF})
        time.sleep(3600)
    if what == "hang_c_busy":
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM, signal.SIGPROF})
        while True:
            pass
    if what == "crash":
        os.kill(os.getpid(), signal.SIGSEGV)
    if what == "exit":
        os._exit(3)
    return "ok"


BUILDERS: Dict[str, Callable[[Ctx, str], dict]] = {
    "_selftest": build_selftest,
    "coco": build_coco, "labelme": build_labelme, "voc": build_voc, "yolo": build_yolo,
    "label_png": build_label_png, "label_tiff": build_label_tiff, "frames": build_frames,
    "intrinsics": build_intrinsics,
}

#: family -> weight, per reader (the random-byte / json-key families of tests/test_formats_fuzz.py weigh most).
FAMILIES: Dict[str, Dict[str, float]] = {
    "coco": {"clean": 0.5, "bytes": 4, "json_keys": 4, "huge_size": 2, "nan_inf": 2, "deep_nesting": 1,
             "special_file": 1, "traversal": 1.5, "huge_ids": 1.5, "many_instances": 0.5, "depth_scale": 1.5,
             "attributes": 1.5, "rle": 1.5, "header_bomb": 1, "pixel_bomb": 0.2},
    "labelme": {"clean": 0.5, "bytes": 4, "json_keys": 4, "huge_size": 2, "nan_inf": 2, "deep_nesting": 1,
                "special_file": 1, "traversal": 1.5, "huge_ids": 1, "many_instances": 0.5, "image_data": 1.5,
                "header_bomb": 1, "pixel_bomb": 0.2},
    "voc": {"clean": 0.5, "bytes": 5, "huge_size": 2, "nan_inf": 2, "deep_nesting": 1, "special_file": 1,
            "traversal": 1.5, "huge_ids": 1.5, "many_instances": 0.5, "entities": 1, "intrinsics": 1.5,
            "header_bomb": 1, "pixel_bomb": 0.2},
    "yolo": {"clean": 0.5, "bytes": 5, "huge_ids": 2, "nan_inf": 2, "many_instances": 0.5, "many_classes": 1,
             "deep_nesting": 1, "yaml_bomb": 0.5, "special_file": 1, "traversal": 1, "header_bomb": 1,
             "pixel_bomb": 0.2},
    "label_png": {"clean": 0.5, "bytes": 5, "json_keys": 2, "many_ids": 1, "huge_ids": 1.5, "deep_nesting": 0.5,
                  "special_file": 1, "header_bomb": 1.5, "pixel_bomb": 0.2, "size_mismatch": 1, "odd_types": 1},
    "label_tiff": {"clean": 0.5, "bytes": 5, "many_ids": 1, "huge_ids": 1.5, "special_file": 1, "header_bomb": 2,
                   "size_mismatch": 1, "odd_types": 1.5},
    "frames": {"clean": 0.5, "bytes": 4, "depth_scale": 3, "depth_formats": 3, "special_file": 1, "huge_size": 1.5,
               "nan_inf": 1.5, "deep_nesting": 1, "header_bomb": 1.5, "pixel_bomb": 0.2},
    "intrinsics": {"clean": 0.5, "bytes": 4, "json_keys": 3, "huge_size": 2, "nan_inf": 3, "distortion": 2,
                   "deep_nesting": 1.5, "special_file": 0.7, "yaml_tags": 1},
}


# ============================================================================ exercising a reader
class CaseTimeout(BaseException):
    """Raised by the per-case timer; a BaseException so that no ``except Exception`` swallows it."""


class BadOutput(Exception):
    pass


def _check_depth(depth, what: str) -> None:
    import numpy as np

    if depth is None:
        return
    if not isinstance(depth, np.ndarray) or depth.dtype != np.float32 or depth.ndim != 2:
        raise BadOutput(f"{what} depth is {getattr(depth, 'dtype', type(depth))}{getattr(depth, 'shape', '')}")
    if not np.isfinite(depth).all() or (depth < 0).any():
        raise BadOutput(f"{what} depth holds NaN / inf / negative values")


def _check_rgb(rgb, what: str) -> None:
    import numpy as np

    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise BadOutput(f"{what} image is {getattr(rgb, 'dtype', type(rgb))}{getattr(rgb, 'shape', '')}")


def _check_sample(sample) -> None:
    import numpy as np

    _check_rgb(sample.image, "sample")
    _check_depth(sample.depth, "sample")
    boxes = np.asarray(sample.instances.boxes)
    if boxes.size and not np.isfinite(boxes).all():
        raise BadOutput("sample boxes are not finite")
    if sample.intrinsics is not None:
        _check_intrinsics(sample.intrinsics)


def _check_intrinsics(intr) -> None:
    import numpy as np

    w, h = intr.size
    us = np.array([0.0, w - 1.0, 0.0, w - 1.0, (w - 1) / 2])
    vs = np.array([0.0, 0.0, h - 1.0, h - 1.0, (h - 1) / 2])
    with np.errstate(all="ignore"):
        xyz = np.asarray(intr.deproject(us, vs, np.ones(5)), np.float64)
    if not np.isfinite(xyz).all():
        raise BadOutput(f"deprojection of the image corners is not finite: {xyz.tolist()[:2]}")


def exercise(target: dict, out_dir: Path, stage: List[str], refusals: Optional[List[str]] = None) -> str:
    """Run the target's reader; returns 'ok' or 'refused' (PomonaError), raises anything else.

    ``refusals`` collects ``stage: message`` of each PomonaError."""
    from pomona.errors import PomonaError

    refusals = [] if refusals is None else refusals

    def refuse(exc: BaseException) -> bool:
        if _is_memory(exc):  # caught and re-raised as ours, but the blow-up happened
            raise exc
        refusals.append(f"{stage[0]}: {type(exc).__name__}: {_message(exc)[:200]}")
        return True

    out_dir.mkdir(parents=True, exist_ok=True)
    refused = False
    kind = target["kind"]
    if kind == "dataset":
        from pomona.data.formats import load_dataset, write_coco
        from pomona.data.info import dataset_info

        for given in (target["fmt"], None):  # the named reader, then format detection
            name = given or "detect"
            try:
                stage[0] = f"open({name})"
                ds = load_dataset(target["path"], given, **target["kwargs"])
                stage[0] = f"decode({name})"
                samples = [ds[i] for i in range(min(2, len(ds)))]
                for s in samples:
                    _check_sample(s)
                stage[0] = f"info({name})"
                dataset_info(ds)
                stage[0] = f"write_coco samples({name})"
                write_coco(samples, out_dir / "fuzz_out.json", categories=ds.categories)
                stage[0] = f"write_coco dataset({name})"
                write_coco(ds, out_dir / "fuzz_out2.json", categories=ds.categories)
            except PomonaError as exc:
                refused = refuse(exc)
    elif kind == "frames":
        from pomona.data.io import load_frame, read_color, read_depth, read_frame_folder

        try:
            stage[0] = "read_frame_folder"
            folder = read_frame_folder(target["path"], **target["direct"])
            stage[0] = "frame"
            for i in range(min(2, len(folder))):
                frame = folder[i]
                _check_rgb(frame.rgb, "frame")
                _check_depth(frame.depth, "frame")
        except PomonaError as exc:
            refused = refuse(exc)
        try:
            stage[0] = "read_depth"
            _check_depth(read_depth(target["depth"], scale=target["direct"].get("depth_scale"),
                                    unit=target["direct"].get("depth_unit")), "read_depth")
        except PomonaError as exc:
            refused = refuse(exc)
        try:
            stage[0] = "read_color"
            _check_rgb(read_color(target["color"]), "read_color")
        except PomonaError as exc:
            refused = refuse(exc)
        try:
            stage[0] = "load_frame"
            frame = load_frame(target["color"], target["depth"], target["intrinsics"], **target["direct"])
            _check_depth(frame.depth, "load_frame")
            if frame.intrinsics is not None:
                _check_intrinsics(frame.intrinsics)
        except PomonaError as exc:
            refused = refuse(exc)
    elif kind == "intrinsics":
        from pomona.camera import Intrinsics

        try:
            stage[0] = "Intrinsics.load"
            intr = Intrinsics.load(target["path"])
            stage[0] = "deproject"
            _check_intrinsics(intr)
            stage[0] = "scaled/round trip"
            w, h = intr.size
            intr.scaled(max(1, w // 2), max(1, h // 2))
            Intrinsics.from_dict(intr.to_dict())
        except PomonaError as exc:
            refused = refuse(exc)
    elif kind == "selftest":
        return _selftest(target["what"], stage, refuse)
    else:
        raise ValueError(f"unknown target kind {kind}")
    return "refused" if refused else "ok"


def _exc_chain(exc: BaseException):
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def _is_memory(exc: BaseException) -> bool:
    for e in _exc_chain(exc):
        if isinstance(e, MemoryError):
            return True
        if type(e).__name__ == "error" and type(e).__module__.startswith("cv2"):
            text = str(e).lower()
            if "insufficient memory" in text or "failed to allocate" in text or "out of memory" in text:
                return True
    return False


def _where(exc: BaseException) -> Tuple[str, str]:
    """(innermost frame inside pomona, innermost frame overall) of an exception's traceback."""
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if _PKG in f.filename]
    frames = [f for f in frames if f.name != "_on_alarm"]
    return (_frame_name(ours[-1]) if ours else "-"), (_frame_name(frames[-1]) if frames else "-")


_PKG = f"{os.sep}pomona{os.sep}"


def _frame_name(frame) -> str:
    name = frame.filename
    name = "pomona/" + name.rsplit(_PKG, 1)[1] if _PKG in name else Path(name).name
    return f"{name}:{frame.lineno} {frame.name}"


def _message(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:300]


# ---------------------------------------------------------------------------- audit hook: reads outside the root
_AUDIT: Dict[str, Any] = {"on": False, "watch": (), "hits": []}


def _audit(event: str, args) -> None:
    if not _AUDIT["on"] or event != "open" or not args:
        return
    path = args[0]
    if isinstance(path, int):
        return
    try:
        path = os.fsdecode(path)
    except Exception:
        return
    norm = os.path.normpath(os.path.join(os.getcwd(), path))
    if any(norm == w or norm.startswith(w + os.sep) for w in _AUDIT["watch"]):
        if len(_AUDIT["hits"]) < 3:
            _AUDIT["hits"].append(norm)


def run_case(spec: dict, work: Path, timeout: float, keep: Optional[Path] = None,
             wall_timeout: Optional[float] = None) -> dict:
    """Build and run one case in this process; never raises (except KeyboardInterrupt).

    ``timeout``: CPU seconds the case may use (``ITIMER_PROF``: a fair measure on a busy machine, where a case
    waits for a core); ``wall_timeout`` (default 3x): wall-clock seconds, for a case blocked without using CPU
    (opening a FIFO)."""
    wall_timeout = 3 * timeout if wall_timeout is None else wall_timeout
    t0 = time.perf_counter()
    result = {"id": spec["id"], "reader": spec["reader"], "family": spec["family"], "seed": spec["seed"]}
    case_dir = keep if keep is not None else work / "case"
    if case_dir.exists() or case_dir.is_symlink():
        if not (case_dir / CASE_TAG).is_file():
            raise SystemExit(f"{case_dir} exists and is not a fuzz case folder; not removing it")
        shutil.rmtree(case_dir)
    rng = random.Random(f"{spec['seed']}:{spec['id']}:{spec['reader']}:{spec['family']}")
    try:
        ctx = Ctx(rng, case_dir)
        target = BUILDERS[spec["reader"]](ctx, spec["family"])
    except Exception as exc:  # a bug in this script, not in pomona
        result.update(outcome="harness_error", exc_type=type(exc).__name__, message=_message(exc),
                      where="-", origin="".join(traceback.format_exception(exc))[-600:], stage="build",
                      detail="", seconds=time.perf_counter() - t0)
        return result
    result["detail"] = "; ".join(ctx.words)[:300]
    stage = ["start"]
    _AUDIT.update(on=spec["reader"] in ("coco", "labelme", "voc"), hits=[],
                  watch=(str(ctx.outside), "/etc", "/dev", "/proc"))
    previous = signal.signal(signal.SIGALRM, _on_alarm), signal.signal(signal.SIGPROF, _on_alarm)
    _TIMER.update(armed=True, cpu=time.process_time(), wall=wall_timeout, started=time.monotonic())
    signal.setitimer(signal.ITIMER_PROF, timeout)
    signal.setitimer(signal.ITIMER_REAL, wall_timeout)
    try:
        refusals: List[str] = []
        t1, c1 = time.perf_counter(), time.process_time()
        outcome = exercise(target, case_dir / "out", stage, refusals)
        _stop_timers()
        result.update(outcome=outcome, run_seconds=round(time.perf_counter() - t1, 3),
                      cpu_seconds=round(time.process_time() - c1, 3))
        if refusals:
            result["refusal"] = refusals[0]
    except CaseTimeout as exc:
        _stop_timers()
        where, origin = _where(exc)
        message = (f"over {timeout:g} s of CPU" if exc.args and exc.args[0] == signal.SIGPROF
                   else f"blocked over {wall_timeout:g} s (wall clock, no CPU used)")
        result.update(outcome="hang", exc_type="Timeout", message=message, where=where, origin=origin)
    except BaseException as exc:  # noqa: B036 - classify everything
        _stop_timers()
        if isinstance(exc, KeyboardInterrupt):
            raise
        where, origin = _where(exc)
        if isinstance(exc, BadOutput):
            outcome = "bad_output"
        elif _is_memory(exc):
            outcome = "memory"
        else:
            outcome = "escaped"
        result.update(outcome=outcome, exc_type=type(exc).__name__, message=_message(exc), where=where,
                      origin=origin)
        if keep is not None:
            result["traceback"] = "".join(traceback.format_exception(exc))
    finally:
        _stop_timers()
        signal.signal(signal.SIGALRM, previous[0])
        signal.signal(signal.SIGPROF, previous[1])
        _AUDIT["on"] = False
    result["stage"] = stage[0]
    if _AUDIT["hits"]:
        result["outside"] = list(_AUDIT["hits"])
    result["seconds"] = round(time.perf_counter() - t0, 3)
    if keep is None:
        shutil.rmtree(case_dir, ignore_errors=True)
    return result


_TIMER: Dict[str, Any] = {"armed": False, "cpu": 0.0, "wall": 0.0, "started": 0.0}
#: a case whose CPU time grew by less than this share of a wall-clock interval is blocked, not busy: a process
#: starved by ``nice`` on a loaded machine still gets a few percent of a core
BUSY_SHARE = 0.01
#: a busy case is stopped after this many wall-clock intervals even if its CPU timer never fires
MAX_WALL_INTERVALS = 20


def _on_alarm(signum, frame):
    if not _TIMER["armed"]:  # both timers fired before Python ran the handlers: only the first counts
        return
    if signum == signal.SIGALRM:
        cpu = time.process_time()
        busy = cpu - _TIMER["cpu"] >= BUSY_SHARE * _TIMER["wall"]
        if busy and time.monotonic() - _TIMER["started"] < MAX_WALL_INTERVALS * _TIMER["wall"]:
            _TIMER["cpu"] = cpu  # waiting for a core, not blocked: the CPU timer decides
            signal.setitimer(signal.ITIMER_REAL, _TIMER["wall"])
            return
    _stop_timers()
    raise CaseTimeout(signum)


def _stop_timers() -> None:
    _TIMER["armed"] = False
    signal.setitimer(signal.ITIMER_PROF, 0)
    signal.setitimer(signal.ITIMER_REAL, 0)


# ============================================================================ worker process
def _vm_size() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def prepare_process(work: Path, mem_gib: float, warmup: bool = True) -> Dict[str, int]:
    """Import the readers, run one clean case of each (``warmup``: so that lazy imports are done and counted in
    the baseline), then set the memory / file-size limits."""
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    import cv2

    cv2.setNumThreads(1)
    sys.addaudithook(_audit)
    if warmup:
        import pomona.camera  # noqa: F401
        import pomona.data.formats  # noqa: F401
        import pomona.data.info  # noqa: F401
        import pomona.data.io  # noqa: F401

        for i, reader in enumerate(READERS):
            res = run_case({"id": -1 - i, "seed": 0, "reader": reader, "family": "clean"}, work, 120.0)
            if res["outcome"] not in ("ok",):
                raise RuntimeError(f"the clean {reader} case is not ok: {res}")
    baseline = _vm_size()
    limit = baseline + int(mem_gib * (1 << 30))
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (FSIZE_LIMIT, FSIZE_LIMIT))
    return {"baseline_vsz": baseline, "limit_as": limit}


def worker_main(args) -> None:
    cmd = os.fdopen(args.cmd_fd, "r")
    res = os.fdopen(args.res_fd, "w")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    os.chdir(work)
    info = prepare_process(work, args.mem_gib, not args.no_warmup)
    res.write(json.dumps({"hello": True, **info}) + "\n")
    res.flush()
    for line in cmd:
        spec = json.loads(line)
        result = run_case(spec, work, args.timeout, wall_timeout=args.wall_timeout)
        result["vsz"] = _vm_size()
        res.write(json.dumps(result) + "\n")
        res.flush()


class Worker:
    def __init__(self, index: int, base: Path, timeout: float, mem_gib: float, log: Optional[Path],
                 grace: float = KILL_GRACE, warmup: bool = True, wall_timeout: Optional[float] = None):
        self.index, self.timeout, self.grace = index, timeout, grace
        self.wall_timeout = 3 * timeout if wall_timeout is None else wall_timeout
        self.work = base / f"w{index}"
        cmd_r, cmd_w = os.pipe()
        res_r, res_w = os.pipe()
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   PYTHONHASHSEED="0", PYTHONDONTWRITEBYTECODE="1")
        out = open(log, "ab") if log else subprocess.DEVNULL
        self.proc = subprocess.Popen(
            [sys.executable, str(THIS), "--worker", "--cmd-fd", str(cmd_r), "--res-fd", str(res_w), "--work",
             str(self.work), "--timeout", str(timeout), "--wall-timeout", str(self.wall_timeout), "--mem-gib",
             str(mem_gib)] + ([] if warmup else ["--no-warmup"]),
            pass_fds=(cmd_r, res_w), stdin=subprocess.DEVNULL, stdout=out, stderr=out, cwd=str(base), env=env)
        if log:
            out.close()
        os.close(cmd_r)
        os.close(res_w)
        self.cmd = os.fdopen(cmd_w, "w")
        self.res_fd = res_r
        self.buffer = b""
        self.case: Optional[dict] = None
        self.deadline = 0.0
        self.info: Dict[str, Any] = {}
        hello = self.read_line(time.monotonic() + 300)
        if hello is None:
            self.kill()
            raise RuntimeError(f"fuzz worker did not start (exit code {self.proc.poll()}); run with --log to see why")
        self.info = json.loads(hello)

    def read_line(self, deadline: float) -> Optional[str]:
        while b"\n" not in self.buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            ready, _, _ = select.select([self.res_fd], [], [], left)
            if not ready:
                return None
            chunk = os.read(self.res_fd, 1 << 16)
            if not chunk:
                return None
            self.buffer += chunk
        line, self.buffer = self.buffer.split(b"\n", 1)
        return line.decode()

    def send(self, spec: dict) -> None:
        self.case = spec
        self.sent = self.progress = time.monotonic()
        self.cpu0 = self.cpu_seen = self.cpu()
        self.cmd.write(json.dumps(spec) + "\n")
        self.cmd.flush()

    def cpu(self) -> float:
        """CPU seconds the worker process has used (user + system)."""
        try:
            with open(f"/proc/{self.proc.pid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            return self.cpu_seen if hasattr(self, "cpu_seen") else 0.0

    def stuck(self, now: float) -> Optional[str]:
        """Why to kill a worker that does not answer (its case is stuck in C code), or None."""
        cpu = self.cpu()
        if cpu > self.cpu_seen + 0.01:
            self.cpu_seen, self.progress = cpu, now
        if cpu - self.cpu0 > self.timeout + self.grace:
            return f"over {self.timeout + self.grace:g} s of CPU without answering (stuck in C code; worker killed)"
        if now - self.progress > self.wall_timeout + self.grace:
            return (f"blocked over {self.wall_timeout + self.grace:g} s without CPU or answer (stuck in C code; "
                    "worker killed)")
        if now - self.sent > MAX_WALL_INTERVALS * self.wall_timeout + self.grace:
            return f"no answer in {now - self.sent:.0f} s (worker killed)"
        return None

    def kill(self) -> None:
        try:
            self.proc.kill()
        except ProcessLookupError:
            pass
        self.proc.wait()
        for f in (self.cmd,):
            try:
                f.close()
            except OSError:
                pass
        os.close(self.res_fd)
        shutil.rmtree(self.work, ignore_errors=True)


class Runner:
    """Runs case specs in ``jobs`` isolated workers; yields one result per case."""

    def __init__(self, jobs: int = 1, timeout: float = DEFAULT_TIMEOUT, mem_gib: float = DEFAULT_MEM_GIB,
                 log: Optional[Path] = None, restart_every: int = 2000, grace: float = KILL_GRACE,
                 warmup: bool = True, wall_timeout: Optional[float] = None):
        self.jobs, self.timeout, self.mem_gib, self.log = max(1, jobs), timeout, mem_gib, log
        self.grace, self.warmup = grace, warmup
        self.wall_timeout = 3 * timeout if wall_timeout is None else wall_timeout
        self.restart_every = restart_every
        self.base = Path(tempfile.mkdtemp(prefix="pomona-fuzz-"))
        self.workers: List[Optional[Worker]] = [None] * self.jobs
        self.done: List[int] = [0] * self.jobs
        self.info: Dict[str, Any] = {}
        self.restarts = 0

    def _worker(self, k: int) -> Worker:
        if self.workers[k] is None:
            self.workers[k] = Worker(k, self.base, self.timeout, self.mem_gib, self.log, self.grace, self.warmup,
                                     self.wall_timeout)
            self.info = self.workers[k].info
            self.done[k] = 0
        return self.workers[k]

    def _retire(self, k: int) -> None:
        w = self.workers[k]
        if w is not None:
            w.kill()
            self.workers[k] = None
            self.restarts += 1

    def run(self, specs: Sequence[dict]):
        pending = list(reversed(specs))
        busy: Dict[int, Worker] = {}
        try:
            while pending or busy:
                for k in range(self.jobs):
                    if k not in busy and pending:
                        w = self._worker(k)
                        w.send(pending.pop())
                        busy[k] = w
                fds = {w.res_fd: k for k, w in busy.items()}
                ready, _, _ = select.select(list(fds), [], [], 1.0)
                now = time.monotonic()
                for k, w in list(busy.items()):
                    if w.res_fd in ready or b"\n" in w.buffer:
                        line = w.read_line(now + 0.5 if w.res_fd in ready else now)
                        if line is None and w.proc.poll() is None:
                            continue  # a partial line: read the rest next round
                        del busy[k]
                        if line is None:  # the worker died
                            code = w.proc.wait()
                            yield self._dead(w.case, code)
                            self._retire(k)
                            continue
                        result = json.loads(line)
                        yield result
                        self.done[k] += 1
                        limit = self.info.get("limit_as", 0)
                        if result.get("vsz", 0) > limit - (1 << 30) or self.done[k] >= self.restart_every:
                            self._retire(k)
                    else:
                        why = w.stuck(now)
                        if why:
                            del busy[k]
                            yield self._dead(w.case, None, why)
                            self._retire(k)
        finally:
            for k in range(self.jobs):
                if self.workers[k] is not None:
                    self.workers[k].kill()
                    self.workers[k] = None
            shutil.rmtree(self.base, ignore_errors=True)

    def _dead(self, spec: dict, code: Optional[int], why: str = "") -> dict:
        out = {"id": spec["id"], "reader": spec["reader"], "family": spec["family"], "seed": spec["seed"],
               "stage": "?", "where": "-", "origin": "-", "detail": ""}
        if code is None:
            out.update(outcome="hang", exc_type="Timeout", message=why)
        else:
            name = signal.Signals(-code).name if code < 0 else f"exit {code}"
            memory = code in (-signal.SIGKILL,)  # the kernel's OOM killer
            out.update(outcome="memory" if memory else "crashed", exc_type=name,
                       message=f"worker died ({name})")
        return out


# ============================================================================ plans
def plan(n: int, seed: int, readers: Sequence[str] = READERS) -> List[dict]:
    """``n`` cases, readers in turn, each case's family drawn by weight from (seed, id)."""
    specs = []
    for i in range(n):
        reader = readers[i % len(readers)]
        fams = FAMILIES[reader]
        rng = random.Random(f"{seed}:{i}:family")
        family = rng.choices(list(fams), weights=list(fams.values()))[0]
        specs.append({"id": i, "seed": seed, "reader": reader, "family": family})
    return specs


def stratified(per_family: int, seed: int, readers: Sequence[str] = READERS,
               skip: Sequence[str] = ()) -> List[dict]:
    """``per_family`` cases of every (reader, family) pair (``skip``: families left out)."""
    specs = []
    for reader in readers:
        for family in FAMILIES[reader]:
            if family in skip:
                continue
            for j in range(per_family):
                specs.append({"id": 1_000_000 + len(specs), "seed": seed, "reader": reader, "family": family})
    return specs


# ============================================================================ crafted checkpoints
MARKER_MODULE = "pomona_trust_marker"
FRAME_W, FRAME_H = 128, 96
CKPT_KINDS = ("clean", "factory", "mixed_factory", "imports", "both", "imports_str", "os_system",
              "train_factory", "model_dotted")


def _api(code: str) -> List[str]:
    """``python -c`` running ``code`` with the checkpoint as ``ckpt``; a PomonaError exits 2 with its message
    (as the command line does)."""
    return ["-c", "import sys\nfrom pomona.errors import PomonaError\nckpt = sys.argv[1]\ntry:\n    "
            + code.replace("\n", "\n    ")
            + "\nexcept PomonaError as exc:\n    print(f'error: {exc}', file=sys.stderr)\n    sys.exit(2)\n",
            "{ckpt}"]


_BACKEND_KINDS = ("clean", "both", "imports_str", "model_dotted", "factory")
CKPT_ENTRIES: Dict[str, Tuple[List[str], Optional[Tuple[str, ...]]]] = {
    # name: (argv after the interpreter, kinds it runs on: None = all)
    "val": (["-m", "pomona", "val", "{ckpt}", "--out", "out"], None),
    "val_data_given": (["-m", "pomona", "val", "{ckpt}", "data.val.source=synthetic",
                        f"data.val.kwargs={{num: 1, seed: 3, size: [{FRAME_W}, {FRAME_H}]}}", "--out", "out"], None),
    "load_model": (_api("from pomona.engine.checkpoint import load_model\nload_model(ckpt)"), None),
    "load_predictor": (_api("from pomona.predict import load_predictor\nload_predictor(ckpt)"), None),
    "exported_weights": (_api("from pomona.engine.checkpoint import export_weights, load_model\n"
                              "load_model(export_weights(ckpt, 'exported.pt', half=True))"), None),
    "finetune_weights": (_api("from pomona.engine.config import load_config\n"
                              "from pomona.engine.train import build_model_from_config\n"
                              "build_model_from_config(load_config(None, ['model.name=solov2_tiny', "
                              "'model.kwargs={min_size: 64, max_size: 64}', 'model.weights=' + ckpt]))"), None),
    "predict_default": (["-m", "pomona", "predict", "--model", "{ckpt}", "{frames}", "--out", "out"], None),
    "predict_reference": (["-m", "pomona", "predict", "--model", "{ckpt}", "{frames}", "--out", "out", "--reference"],
                          None),
    "predict_bf16": (["-m", "pomona", "predict", "--model", "{ckpt}", "{frames}", "--out", "out", "--precision",
                      "bf16"], _BACKEND_KINDS),
    "predict_onnxruntime": (["-m", "pomona", "predict", "--model", "{ckpt}", "{frames}", "--out", "out",
                             "--backend", "onnxruntime"], _BACKEND_KINDS),
    "predict_openvino": (["-m", "pomona", "predict", "--model", "{ckpt}", "{frames}", "--out", "out",
                          "--backend", "openvino"], _BACKEND_KINDS),
    "predict_compile": (["-m", "pomona", "predict", "--model", "{ckpt}", "{frames}", "--out", "out",
                         "--backend", "compile"], ("both", "imports_str", "model_dotted")),
    "demo": (["-m", "pomona", "demo", "--model", "{ckpt}", "--num", "1", "--size", f"{FRAME_W}x{FRAME_H}",
              "--real", "0", "--out", "out"], None),
    "model_info": (["-m", "pomona", "model", "info", "{ckpt}", "--input", f"{FRAME_W}x{FRAME_H}", "--no-latency"],
                   None),
}

_MAKE_CHECKPOINTS = r"""
import copy, sys
from pathlib import Path
import numpy as np, cv2, torch
torch.set_num_threads(1)
from pomona.camera import Intrinsics
from pomona.engine.checkpoint import load_checkpoint, save_checkpoint
from pomona.engine.config import load_config
from pomona.models import build_model
folder, W, H, marker_module = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
kwargs = {"num_classes": 1, "min_size": 64, "max_size": 64}
torch.manual_seed(0)
model = build_model("solov2_tiny", **kwargs).eval()
config = load_config(None, [
    "model.name=solov2_tiny", "model.kwargs={min_size: 64, max_size: 64}", "train.device=cpu",
    "data.train.source=synthetic", "data.train.kwargs={num: 2, seed: 0}",
    "data.val.source=synthetic", f"data.val.kwargs={{num: 1, seed: 3, size: [{W}, {H}]}}",
    "eval.flops=false", "eval.max_overlays=0"])
def save(name, cfg, model_name="solov2_tiny"):
    save_checkpoint(folder / f"{name}.pt", model, model_name="solov2_tiny", model_kwargs=kwargs, config=cfg,
                    categories=["apple"])
    if model_name != "solov2_tiny":  # edit the stored identity, as an attacker would
        data = torch.load(folder / f"{name}.pt", weights_only=True)
        data["model_name"] = model_name
        torch.save(data, folder / f"{name}.pt")
save("clean", config)
stored = load_checkpoint(folder / "clean.pt")["config"]
run = {"source": "factory", "factory": "subprocess:run",
       "kwargs": {"args": [sys.executable, "-c", "open('marker_factory', 'w').close()"]}}
system = {"source": "factory", "factory": "os:system", "kwargs": {"command": "touch marker_system"}}
def edited(**changes):
    cfg = copy.deepcopy(stored)
    for key, value in changes.items():
        if key == "imports":
            cfg["imports"] = value
        else:
            cfg["data"][key] = value
    return cfg
synthetic = {"source": "synthetic", "kwargs": stored["data"]["val"]["kwargs"]}
save("factory", edited(val=run))
save("mixed_factory", edited(val={"source": "mixed", "datasets": [synthetic, run]}))
save("imports", edited(imports=[marker_module]))
save("both", edited(val=run, imports=[marker_module]))
save("imports_str", edited(imports=marker_module))
save("os_system", edited(val=system))
save("train_factory", edited(train=run))
cfg = copy.deepcopy(stored)
cfg["model"]["name"] = marker_module + ":build"
save("model_dotted", cfg, model_name=marker_module + ":build")
frames = folder / "frames"
frames.mkdir()
cv2.imwrite(str(frames / "s_color.png"), np.full((H, W, 3), 120, np.uint8))
cv2.imwrite(str(frames / "s_depth.png"), np.full((H, W), 700, np.uint16))
Intrinsics(W, H, fx=122.0, fy=121.0, cx=63.6, cy=48.6).save(frames / "intrinsics.json")
print("ok")
"""

_MARKER_SOURCE = ("open('marker_import', 'w').close()\n"
                  "def build(**kwargs):\n    open('marker_build', 'w').close()\n")


def checkpoint_cases(kinds: Sequence[str] = CKPT_KINDS, entries: Optional[Sequence[str]] = None) -> List[dict]:
    cases = []
    for entry, (argv, only) in CKPT_ENTRIES.items():
        if entries is not None and entry not in entries:
            continue
        for kind in kinds:
            if only is None or kind in only:
                cases.append({"entry": entry, "kind": kind})
    return cases


def run_checkpoint_cases(cases: Sequence[dict], timeout: float = 300.0, jobs: int = 1,
                         progress: Optional[Callable[[str], None]] = None) -> List[dict]:
    """Each case in its own process and fresh folder (holding the marker module); returns one result each."""
    base = Path(tempfile.mkdtemp(prefix="pomona-ckpt-"))
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONDONTWRITEBYTECODE="1")
    env.pop("PYTHONPATH", None)
    try:
        made = subprocess.run([sys.executable, "-c", _MAKE_CHECKPOINTS, str(base), str(FRAME_W), str(FRAME_H),
                               MARKER_MODULE], capture_output=True, text=True, env=env, cwd=str(base), timeout=600)
        if made.returncode != 0:
            raise RuntimeError(f"could not build the crafted checkpoints:\n{made.stderr[-2000:]}")
        results: List[dict] = []
        queue = list(enumerate(cases))
        running: List[Tuple[dict, Path, subprocess.Popen, float, Any]] = []
        while queue or running:
            while queue and len(running) < max(1, jobs):
                i, case = queue.pop(0)
                folder = base / f"case{i}_{case['entry']}_{case['kind']}"
                folder.mkdir()
                (folder / f"{MARKER_MODULE}.py").write_text(_MARKER_SOURCE)
                argv = [a.replace("{ckpt}", str(base / f"{case['kind']}.pt")).replace("{frames}", str(base / "frames"))
                        for a in CKPT_ENTRIES[case["entry"]][0]]
                log = open(folder / "log.txt", "w+")
                proc = subprocess.Popen([sys.executable, *argv], cwd=str(folder), env=env, stdout=log,
                                        stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
                running.append((case, folder, proc, time.monotonic(), log))
            time.sleep(0.2)
            for item in list(running):
                case, folder, proc, started, log = item
                code = proc.poll()
                elapsed = time.monotonic() - started
                if code is None and elapsed < timeout:
                    continue
                if code is None:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
                running.remove(item)
                log.seek(0)
                text = log.read()
                log.close()
                markers = sorted(p.name for p in folder.iterdir() if p.name.startswith("marker"))
                if markers:
                    outcome = "CODE RAN"
                elif code is None:
                    outcome = "timeout"
                elif code == 0:
                    outcome = "loaded"
                elif "Traceback (most recent call last)" in text:
                    outcome = "error"
                else:
                    outcome = "refused"
                lines = [ln for ln in text.strip().splitlines() if ln.strip()]
                results.append(dict(case, outcome=outcome, markers=markers, code=code,
                                    seconds=round(elapsed, 1), message=(lines[-1] if lines else "")[:400]))
                if progress:
                    progress(f"{case['entry']:20s} {case['kind']:14s} {outcome:8s} {elapsed:5.1f} s")
        return results
    finally:
        shutil.rmtree(base, ignore_errors=True)


def checkpoint_report(results: Sequence[dict]) -> str:
    lines = ["## Crafted checkpoints (each run in its own process)", "",
             "| entry point | runs | code ran (marker) | refused | loaded, stored code inert | error (traceback) | "
             "timeout | clean control |", "|---|---:|---:|---:|---:|---:|---:|---|"]
    by_entry: Dict[str, List[dict]] = defaultdict(list)
    for r in results:
        by_entry[r["entry"]].append(r)
    total = Counter()
    for entry, rows in by_entry.items():
        crafted = [r for r in rows if r["kind"] != "clean"]
        c = Counter(r["outcome"] for r in crafted)
        total.update(c)
        clean = [r for r in rows if r["kind"] == "clean"]
        control = (clean[0]["outcome"] if clean else "-") if not clean or clean[0]["outcome"] == "loaded" else \
            f"**{clean[0]['outcome']}**"
        lines.append(f"| {entry} | {len(crafted)} | {c['CODE RAN']} | {c['refused']} | {c['loaded']} | {c['error']} "
                     f"| {c['timeout']} | {control} |")
    lines.append(f"| **all** | {sum(total.values())} | **{total['CODE RAN']}** | {total['refused']} | "
                 f"{total['loaded']} | {total['error']} | {total['timeout']} | |")
    bad = [r for r in results if r["outcome"] in ("CODE RAN", "error", "timeout")
           or (r["kind"] == "clean" and r["outcome"] != "loaded")]
    if bad:
        lines += ["", "Runs that need a look:", ""]
        for r in bad:
            lines.append(f"- {r['entry']} / {r['kind']}: **{r['outcome']}** {r['markers'] or ''} "
                         f"(exit {r['code']}): `{r['message'][:250]}`")
    return "\n".join(lines)


# ============================================================================ report
def table(results: Sequence[dict], readers: Sequence[str] = READERS, timeout: float = DEFAULT_TIMEOUT) -> str:
    cols = ["ok", "refused", "escaped", "hang", "memory", "crashed", "bad_output"]
    head = (f"| reader | cases | ok | refused (PomonaError) | escaped exceptions | hangs > {timeout:g} s | "
            "over memory limit | crashed | bad output | opened outside root |")
    lines = [head, "|---|" + "---:|" * 9]
    total = Counter()
    for reader in list(readers) + ["**all**"]:
        rows = [r for r in results if reader == "**all**" or r["reader"] == reader]
        if not rows:
            continue
        c = Counter(r["outcome"] for r in rows)
        outside = sum(1 for r in rows if r.get("outside"))
        harness = c.get("harness_error", 0)
        cells = [str(len(rows))] + [str(c.get(k, 0)) for k in cols] + [str(outside)]
        if harness:
            cells[-1] += f" (+{harness} harness errors)"
        name = reader if reader == "**all**" else f"`{reader}`"
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        total.update(c)
    return "\n".join(lines)


def distinct(results: Sequence[dict], outcomes: Sequence[str] = FAILURES) -> List[dict]:
    groups: Dict[Tuple, dict] = {}
    for r in results:
        if r["outcome"] not in outcomes:
            continue
        key = (r["outcome"], r.get("exc_type"), r["reader"], r["family"], r.get("where"))
        g = groups.setdefault(key, {"outcome": r["outcome"], "exc_type": r.get("exc_type"), "reader": r["reader"],
                                    "family": r["family"], "where": r.get("where"), "origin": r.get("origin"),
                                    "stage": r.get("stage"), "message": r.get("message", ""), "ids": [],
                                    "details": [], "count": 0})
        g["count"] += 1
        if len(g["ids"]) < 3:
            g["ids"].append(r["id"])
            g["details"].append(r.get("detail", ""))
    order = {o: i for i, o in enumerate(FAILURES)}
    return sorted(groups.values(), key=lambda g: (order.get(g["outcome"], 9), g["reader"], -g["count"]))


def distinct_outside(results: Sequence[dict]) -> List[dict]:
    groups: Dict[Tuple, dict] = {}
    for r in results:
        if not r.get("outside"):
            continue
        g = groups.setdefault((r["reader"], r["family"], r["outcome"]), {
            "reader": r["reader"], "family": r["family"], "outcome": r["outcome"], "count": 0, "ids": [],
            "paths": []})
        g["count"] += 1
        if len(g["ids"]) < 3:
            g["ids"].append(r["id"])
            g["paths"].append(r["outside"][0])
    return sorted(groups.values(), key=lambda g: -g["count"])


def failure_report(results: Sequence[dict], seed: int) -> str:
    groups = distinct(results)
    lines = [f"## Distinct failures ({len(groups)} groups: outcome, exception type, reader, mutation family, pomona "
             "frame)", ""]
    if not groups:
        lines.append("None.")
    for g in groups:
        ids = ", ".join(str(i) for i in g["ids"])
        lines.append(f"- **{g['outcome']}** `{g['exc_type']}` in `{g['reader']}` / {g['family']} ({g['count']} "
                     f"cases, stage {g['stage']}) at `{g['where']}` (innermost `{g['origin']}`): "
                     f"{g['message'][:200]!r}")
        for i, d in zip(g["ids"], g["details"]):
            lines.append(f"    - case {i}: {d[:160]}")
        lines.append(f"    - repro: `python benchmarks/fuzz_hardening.py --seed {seed} --repro {g['ids'][0]} "
                     f"--reader {g['reader']} --family {g['family']}`  (cases {ids})")
    outside = distinct_outside(results)
    if outside:
        lines += ["", "## Files opened outside the dataset folder (COCO / Labelme / VOC)", ""]
        for g in outside:
            lines.append(f"- `{g['reader']}` / {g['family']} ({g['count']} cases, outcome {g['outcome']}): "
                         f"opened `{g['paths'][0]}`; cases {', '.join(map(str, g['ids']))}")
    return "\n".join(lines)


def _cpu_summary(results: Sequence[dict]) -> str:
    """CPU time of the cases that answered (the hangs excluded), for estimating a longer run."""
    cpu = sorted(r["cpu_seconds"] for r in results if "cpu_seconds" in r)
    if not cpu:
        return ""
    p99 = cpu[min(len(cpu) - 1, int(0.99 * len(cpu)))]
    return (f"CPU of the cases that finished: {sum(cpu):.0f} s in all, median {1000 * cpu[len(cpu) // 2]:.0f} ms, "
            f"p99 {1000 * p99:.0f} ms, max {cpu[-1]:.1f} s.")


# ============================================================================ command line
def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--cases", type=int, default=2000, help="fuzz cases over all readers (default 2000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1: 2-core machine)")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT, help="CPU seconds per case (default 10)")
    p.add_argument("--wall-timeout", type=float, default=None,
                   help="wall-clock seconds per case, for blocked cases (default 3x --timeout)")
    p.add_argument("--mem-gib", type=float, default=DEFAULT_MEM_GIB,
                   help="address space a case may add to the worker's baseline (default 2 GiB)")
    p.add_argument("--readers", default=",".join(READERS), help="comma-separated subset of " + ",".join(READERS))
    p.add_argument("--families", help="comma-separated mutation families to keep (default: all)")
    p.add_argument("--stratified", type=int, default=0, metavar="K",
                   help="instead of --cases: K cases of every (reader, family) pair")
    p.add_argument("--checkpoints", action="store_true", help="also run the crafted-checkpoint cases")
    p.add_argument("--only-checkpoints", action="store_true", help="only the crafted-checkpoint cases")
    p.add_argument("--ckpt-timeout", type=float, default=300.0, help="seconds per checkpoint run (default 300)")
    p.add_argument("--ckpt-entries", help="comma-separated subset of " + ",".join(CKPT_ENTRIES))
    p.add_argument("--ckpt-kinds", help="comma-separated subset of " + ",".join(CKPT_KINDS))
    p.add_argument("--out", help="JSON file of every non-ok case (and the checkpoint runs)")
    p.add_argument("--log", help="append the workers' stdout/stderr to this file")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--repro", type=int, metavar="ID", help="run one case in this process and show its traceback")
    p.add_argument("--reader", help="with --repro: the reader (default: as planned for ID)")
    p.add_argument("--family", help="with --repro: the family (default: as planned for ID)")
    p.add_argument("--keep", help="with --repro: build the case in this folder and keep it")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--cmd-fd", type=int, help=argparse.SUPPRESS)
    p.add_argument("--res-fd", type=int, help=argparse.SUPPRESS)
    p.add_argument("--work", help=argparse.SUPPRESS)
    p.add_argument("--no-warmup", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        worker_main(args)
        return 0
    readers = [r.strip() for r in args.readers.split(",") if r.strip()]
    unknown = set(readers) - set(READERS)
    if unknown:
        p.error(f"unknown readers {sorted(unknown)}")
    if args.repro is not None:
        return repro(args)
    say = (lambda text: None) if args.quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    results: List[dict] = []
    sections: List[str] = []
    t0 = time.perf_counter()
    runner = None
    if not args.only_checkpoints:
        specs = stratified(args.stratified, args.seed, readers) if args.stratified else plan(args.cases, args.seed,
                                                                                           readers)
        if args.families:
            keep = set(args.families.split(","))
            specs = [spec for spec in specs if spec["family"] in keep]
        runner = Runner(args.jobs, args.timeout, args.mem_gib, Path(args.log) if args.log else None,
                        wall_timeout=args.wall_timeout)
        last = time.perf_counter()
        for k, r in enumerate(runner.run(specs), start=1):
            results.append(r)
            if r["outcome"] not in ("ok", "refused"):
                say(f"  case {r['id']} {r['reader']}/{r['family']}: {r['outcome']} {r.get('exc_type')} "
                    f"{r.get('message', '')[:120]!r} [{r.get('detail', '')[:100]}]")
            if time.perf_counter() - last > 30 or k == len(specs):
                last = time.perf_counter()
                c = Counter(x["outcome"] for x in results)
                say(f"{k}/{len(specs)} cases, {time.perf_counter() - t0:.0f} s: " + ", ".join(
                    f"{o} {c[o]}" for o in OUTCOMES if c[o]))
        elapsed = time.perf_counter() - t0
        info = runner.info
        sections.append(
            f"# pomona fuzz hardening: {len(results)} cases, seed {args.seed}\n\n"
            f"{elapsed:.0f} s wall ({1000 * elapsed / max(1, len(results)):.0f} ms per case) with {args.jobs} "
            f"worker(s); limits per case: {args.timeout:g} s of CPU / {runner.wall_timeout:g} s wall clock, "
            f"address space {info.get('baseline_vsz', 0) / 2**30:.2f} GiB worker baseline + {args.mem_gib:g} GiB = "
            f"{info.get('limit_as', 0) / 2**30:.2f} GiB; "
            f"{runner.restarts} worker restarts. {_cpu_summary(results)}"
            + "".join(f" {k}={v} is set." for k, v in sorted(os.environ.items()) if k.startswith("POMONA_MAX"))
            + "\n\n"
            + table(results, readers, args.timeout) + "\n\n" +
            failure_report(results, args.seed))
    ckpt_results: List[dict] = []
    if args.checkpoints or args.only_checkpoints:
        t1 = time.perf_counter()
        kinds = args.ckpt_kinds.split(",") if args.ckpt_kinds else CKPT_KINDS
        entries = args.ckpt_entries.split(",") if args.ckpt_entries else None
        ckpt_results = run_checkpoint_cases(checkpoint_cases(kinds, entries), args.ckpt_timeout, args.jobs,
                                            progress=say)
        sections.append(checkpoint_report(ckpt_results) + f"\n\n({time.perf_counter() - t1:.0f} s)")
    print("\n\n".join(sections))
    if args.out:
        Path(args.out).write_text(json.dumps({
            "seed": args.seed, "cases": len(results), "limits": runner.info if runner else {},
            "counts": dict(Counter(r["outcome"] for r in results)),
            "non_ok": [r for r in results if r["outcome"] != "ok" or r.get("outside")],
            "checkpoints": ckpt_results}, indent=1, default=str))
    failed = any(r["outcome"] in FAILURES for r in results) or any(
        r["outcome"] in ("CODE RAN",) for r in ckpt_results)
    return 1 if failed else 0


def repro(args) -> int:
    if args.reader and args.family:
        spec = {"id": args.repro, "seed": args.seed, "reader": args.reader, "family": args.family}
    else:
        spec = plan(args.repro + 1, args.seed, [r for r in args.readers.split(",") if r])[args.repro]
    work = Path(tempfile.mkdtemp(prefix="pomona-fuzz-repro-"))
    keep = Path(args.keep).resolve() if args.keep else work / "case"
    os.chdir(work)
    info = prepare_process(work, args.mem_gib)
    result = run_case(spec, work, args.timeout, keep=keep, wall_timeout=args.wall_timeout)
    tb = result.pop("traceback", None)
    print(json.dumps(dict(result, limits=info), indent=1, default=str))
    if tb:
        print(tb)
    print(f"case files: {keep}" if args.keep else "")
    os.chdir(REPO)
    shutil.rmtree(work, ignore_errors=True)  # the case itself is under --keep when given
    return 0


if __name__ == "__main__":
    sys.exit(main())
