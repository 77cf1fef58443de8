"""Masks written as 1-bit greyscale PNGs: the rows packed 8 pixels to a byte (``numpy.packbits``)
and deflated by ``zlib`` at level 1, in the three chunks a PNG needs. Lossless (read back as
0 / 255 by any PNG reader), and about a fifth of the time OpenCV's bilevel ``imwrite`` takes,
which was a tenth of the time of ``torchtrack masks`` on 2-megapixel videos."""
from __future__ import annotations

import struct
import zlib
import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def mask_png(mask: np.ndarray) -> bytes:
    """``mask`` (H, W) uint8 (non-zero: foreground) -> the bytes of a 1-bit greyscale PNG
    (written by ``io.outputs.write_bytes``, as every output is)."""
    H, W = mask.shape
    packed = np.packbits(mask, axis=1)                      # most significant bit first, as PNG has it
    rows = np.zeros((H, packed.shape[1] + 1), np.uint8)     # each row led by its filter type, 0 (none)
    rows[:, 1:] = packed
    header = struct.pack(">IIBBBBB", W, H, 1, 0, 0, 0, 0)   # bit depth 1, greyscale, no interlace
    data = zlib.compress(rows.tobytes(), 1)
    return SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", data) + _chunk(b"IEND", b"")
