"""Image size from the file header alone, so that a declared size is checked before anything is decoded.

OpenCV allocates the whole image from its header before it notices that the data is missing (a
100-byte PNG declaring 20000x20000 makes it allocate 1.2 GB), and Pillow refuses sizes by a limit of
its own. This parser reads only the header bytes of the formats OpenCV decodes for us: PNG, JPEG,
BMP, GIF, WebP, TIFF / BigTIFF, PNM / PAM / PFM and OpenEXR (every part of a multi-part file).

:func:`header_size` returns ``(width, height, pixels)`` (``pixels`` sums the parts of a multi-part
EXR), ``None`` for a format it does not know, and raises :class:`HeaderError` for a known format
whose header is truncated or malformed.
"""

from __future__ import annotations

import struct
from typing import BinaryIO, Callable, NamedTuple, Optional, Union

__all__ = ["HeaderSize", "HeaderError", "header_size", "FORMAT_NAMES"]

FORMAT_NAMES = "PNG, JPEG, BMP, GIF, WebP, TIFF, PNM/PAM/PFM or OpenEXR"


class HeaderError(ValueError):
    """A known image format whose header cannot be read."""


class HeaderSize(NamedTuple):
    width: int
    height: int
    pixels: int


ReadAt = Callable[[int, int], bytes]


def header_size(source: Union[bytes, bytearray, memoryview, BinaryIO]) -> Optional[HeaderSize]:
    """``(width, height, pixels)`` from the header of encoded image bytes or a binary file object."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source) if not isinstance(source, bytes) else source

        def read_at(offset: int, n: int) -> bytes:
            return data[offset : offset + n] if offset >= 0 else b""
    else:
        fh = source

        def read_at(offset: int, n: int) -> bytes:
            if offset < 0 or offset > 1 << 62:
                return b""
            fh.seek(offset)
            return fh.read(n)

    head = read_at(0, 64)
    for magic, parser in _PARSERS:
        if head.startswith(magic):
            size = parser(read_at, head)
            if size.width < 0 or size.height < 0:
                raise HeaderError("negative image size in the header")
            return size
    return None


def _need(data: bytes, n: int) -> bytes:
    if len(data) < n:
        raise HeaderError("truncated image header")
    return data


def _size(width: int, height: int) -> HeaderSize:
    return HeaderSize(int(width), int(height), int(width) * int(height))


def _png(read_at: ReadAt, head: bytes) -> HeaderSize:
    _need(head, 24)
    if head[12:16] != b"IHDR":
        raise HeaderError("PNG without IHDR chunk")
    return _size(*struct.unpack(">II", head[16:24]))


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg(read_at: ReadAt, head: bytes) -> HeaderSize:
    pos = 2
    for _ in range(100_000):  # markers before the frame header; a real file has a few dozen
        byte = read_at(pos, 1)
        if not byte:
            raise HeaderError("JPEG without a frame header (SOF)")
        if byte != b"\xff":
            raise HeaderError("corrupt JPEG marker sequence")
        marker = read_at(pos + 1, 1)
        if not marker:
            raise HeaderError("truncated JPEG header")
        m = marker[0]
        if m == 0xFF:  # fill byte
            pos += 1
            continue
        if m == 0x01 or 0xD0 <= m <= 0xD8:  # stand-alone markers
            pos += 2
            continue
        if m in (0xD9, 0xDA):
            raise HeaderError("JPEG image data before its frame header (SOF)")
        length_bytes = _need(read_at(pos + 2, 2), 2)
        (length,) = struct.unpack(">H", length_bytes)
        if length < 2:
            raise HeaderError("corrupt JPEG segment length")
        if m in _SOF:
            body = _need(read_at(pos + 4, 5), 5)
            height, width = struct.unpack(">HH", body[1:5])
            return _size(width, height)
        pos += 2 + length
    raise HeaderError("JPEG without a frame header (SOF)")


def _bmp(read_at: ReadAt, head: bytes) -> HeaderSize:
    _need(head, 26)
    (dib,) = struct.unpack("<I", head[14:18])
    if dib == 12:
        width, height = struct.unpack("<HH", head[18:22])
    else:
        width, height = struct.unpack("<ii", head[18:26])
    return _size(width, abs(height))


def _gif(read_at: ReadAt, head: bytes) -> HeaderSize:
    _need(head, 10)
    return _size(*struct.unpack("<HH", head[6:10]))


def _webp(read_at: ReadAt, head: bytes) -> HeaderSize:
    _need(head, 16)
    if head[8:12] != b"WEBP":
        raise HeaderError("RIFF file that is not WebP")
    chunk = head[12:16]
    if chunk == b"VP8X":
        body = _need(head, 30)[24:30]
        return _size(int.from_bytes(body[0:3], "little") + 1, int.from_bytes(body[3:6], "little") + 1)
    if chunk == b"VP8L":
        body = _need(head, 25)[20:25]
        if body[0] != 0x2F:
            raise HeaderError("corrupt lossless WebP header")
        bits = int.from_bytes(body[1:5], "little")
        return _size((bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1)
    if chunk == b"VP8 ":
        body = _need(head, 30)[20:30]
        if body[3:6] != b"\x9d\x01\x2a":
            raise HeaderError("corrupt lossy WebP header")
        width, height = struct.unpack("<HH", body[6:10])
        return _size(width & 0x3FFF, height & 0x3FFF)
    raise HeaderError(f"WebP with unknown first chunk {chunk!r}")


_TIFF_TYPES = {3: ("H", 2), 4: ("I", 4), 16: ("Q", 8), 8: ("h", 2), 9: ("i", 4), 17: ("q", 8)}


def _tiff(read_at: ReadAt, head: bytes) -> HeaderSize:
    _need(head, 8)
    endian = "<" if head[:2] == b"II" else ">"
    (version,) = struct.unpack(endian + "H", head[2:4])
    if version == 42:
        (offset,) = struct.unpack(endian + "I", head[4:8])
        count_fmt, count_size, entry_size, value_size, count_field = "H", 2, 12, 4, "I"
    elif version == 43:
        _need(head, 16)
        (offset,) = struct.unpack(endian + "Q", head[8:16])
        count_fmt, count_size, entry_size, value_size, count_field = "Q", 8, 20, 8, "Q"
    else:
        raise HeaderError("TIFF with an unknown version")
    (count,) = struct.unpack(endian + count_fmt, _need(read_at(offset, count_size), count_size))
    if count > 10_000:
        raise HeaderError("TIFF directory with too many entries")
    entries = _need(read_at(offset + count_size, count * entry_size), count * entry_size)
    found = {}
    for k in range(count):
        entry = entries[k * entry_size : (k + 1) * entry_size]
        tag, kind = struct.unpack(endian + "HH", entry[:4])
        if tag not in (256, 257):
            continue
        if kind not in _TIFF_TYPES:
            raise HeaderError(f"TIFF size tag of unexpected type {kind}")
        fmt, size = _TIFF_TYPES[kind]
        (n,) = struct.unpack(endian + count_field, entry[4 : 4 + struct.calcsize(count_field)])
        value_at = 4 + struct.calcsize(count_field)
        if n < 1 or size > value_size:
            raise HeaderError("malformed TIFF size tag")
        (found[tag],) = struct.unpack(endian + fmt, entry[value_at : value_at + size])
    if 256 not in found or 257 not in found:
        raise HeaderError("TIFF without image width and length")
    return _size(found[256], found[257])


def _pnm_tokens(read_at: ReadAt, count: int, start: int = 2) -> list:
    """The first ``count`` whitespace-separated tokens after the magic, skipping ``#`` comments."""
    data = read_at(0, 4096)
    tokens, pos = [], start
    while len(tokens) < count:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if pos >= len(data):
            raise HeaderError("truncated PNM header")
        if data[pos : pos + 1] == b"#":
            end = data.find(b"\n", pos)
            if end < 0:
                raise HeaderError("truncated PNM header")
            pos = end + 1
            continue
        end = pos
        while end < len(data) and not data[end : end + 1].isspace():
            end += 1
        tokens.append(data[pos:end])
        pos = end
    return tokens


def _pnm(read_at: ReadAt, head: bytes) -> HeaderSize:
    if head[1:2] == b"7":
        return _pam(read_at)
    width, height = _pnm_tokens(read_at, 2)
    try:
        return _size(int(width), int(height))
    except ValueError:
        raise HeaderError("malformed PNM size") from None


def _pam(read_at: ReadAt) -> HeaderSize:
    data = read_at(0, 4096)
    end = data.find(b"ENDHDR")
    if end < 0:
        raise HeaderError("truncated PAM header")
    fields = {}
    for line in data[3:end].splitlines():
        parts = line.split()
        if len(parts) >= 2 and not parts[0].startswith(b"#"):
            fields[parts[0].upper()] = parts[1]
    try:
        return _size(int(fields[b"WIDTH"]), int(fields[b"HEIGHT"]))
    except (KeyError, ValueError):
        raise HeaderError("PAM header without WIDTH and HEIGHT") from None


def _exr(read_at: ReadAt, head: bytes) -> HeaderSize:
    (flags,) = struct.unpack("<I", _need(head, 8)[4:8])
    multipart = bool(flags & 0x1000)
    pos, parts, total = 8, [], 0
    data = read_at(0, 1 << 20)  # headers are small; attributes past 1 MiB are not depth files
    for _part in range(1000):
        window = None
        while True:
            if pos >= len(data):
                raise HeaderError("truncated OpenEXR header")
            if data[pos] == 0:  # end of this header
                pos += 1
                break
            name_end = data.find(b"\0", pos)
            type_end = data.find(b"\0", name_end + 1) if name_end >= 0 else -1
            if name_end < 0 or type_end < 0 or type_end + 5 > len(data):
                raise HeaderError("truncated OpenEXR header")
            name = data[pos:name_end]
            (size,) = struct.unpack("<i", data[type_end + 1 : type_end + 5])
            value_at = type_end + 5
            if size < 0 or value_at + size > len(data):
                raise HeaderError("truncated OpenEXR header")
            if name == b"dataWindow":
                if size != 16:
                    raise HeaderError("malformed OpenEXR dataWindow")
                x0, y0, x1, y1 = struct.unpack("<iiii", data[value_at : value_at + 16])
                window = (x1 - x0 + 1, y1 - y0 + 1)
            pos = value_at + size
        if window is None:
            raise HeaderError("OpenEXR header without dataWindow")
        parts.append(window)
        total += max(window[0], 0) * max(window[1], 0)
        if not multipart or (pos < len(data) and data[pos] == 0):
            break
    width, height = max(parts, key=lambda wh: wh[0] * wh[1])
    return HeaderSize(int(width), int(height), int(total))


_PARSERS = (
    (b"\x89PNG\r\n\x1a\n", _png),
    (b"\xff\xd8", _jpeg),
    (b"BM", _bmp),
    (b"GIF87a", _gif),
    (b"GIF89a", _gif),
    (b"RIFF", _webp),
    (b"II*\x00", _tiff),
    (b"MM\x00*", _tiff),
    (b"II+\x00", _tiff),
    (b"MM\x00+", _tiff),
    (b"P1", _pnm), (b"P2", _pnm), (b"P3", _pnm), (b"P4", _pnm), (b"P5", _pnm), (b"P6", _pnm),
    (b"P7", _pnm), (b"PF", _pnm), (b"Pf", _pnm),
    (b"v/1\x01", _exr),
)
