"""Integrity of a prepared dataset's stored frames, without decoding them.

Every byte of a PNG after its 8-byte signature lies in a chunk (length, type, data, CRC-32 of type and
data), so walking the chunks and checking each CRC finds any garbage in a frame: a changed byte fails
its chunk's CRC, a changed length runs the walk off its chunk boundaries. That is a checksum prepare
already wrote (PIL writes the CRCs), costs a CRC-32 pass over the frame bytes (no zlib inflate), and
catches what a decode may not: PIL decodes some damaged IDAT data without an error.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

if TYPE_CHECKING:
    import datasets

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_U32 = struct.Struct(">I")
_BATCH_ROWS = 16  # clips per Arrow batch read; frames are viewed in place, never copied


def png_damage(data: Any) -> str | None:
    """What is wrong with one PNG's bytes (any buffer), or None when every chunk's CRC holds and the
    file ends with its IEND chunk."""
    m = memoryview(data).cast("B")
    n = len(m)
    if m[:8] != PNG_SIGNATURE:
        return f"no PNG signature ({n} bytes)"
    i = 8
    while i + 12 <= n:
        (length,) = _U32.unpack_from(m, i)
        end = i + 8 + length
        if end + 4 > n:
            return f"the chunk at byte {i} claims {length} bytes, past the end of the {n}-byte frame"
        if zlib.crc32(m[i + 4 : end]) != _U32.unpack_from(m, end)[0]:
            return f"the {bytes(m[i + 4 : i + 8])!r} chunk at byte {i} fails its CRC"
        if m[i + 4 : i + 8] == b"IEND":
            return None if end + 4 == n else f"{n - end - 4} bytes after the IEND chunk"
        i = end + 4
    return f"no IEND chunk: the frame is cut short ({n} bytes)"


def damaged_frames(ds: datasets.Dataset, column: str = "frames") -> Iterator[tuple[int, int, str]]:
    """(row, index in the row's frame list, what is wrong) of every stored frame of ``ds`` (a column of
    ``datasets.Image(decode=False)`` lists) that is missing or fails ``png_damage``, in order."""
    row = 0
    for batch in ds.select_columns([column]).with_format("arrow").iter(batch_size=_BATCH_ROWS):
        for lists in batch.column(column).chunks:  # never combined: a chunk's offsets fit its type
            for k, j, what in _damaged_in_chunk(lists):
                yield row + k, j, what
            row += len(lists)


def _damaged_in_chunk(lists: pa.ListArray) -> Iterator[tuple[int, int, str]]:
    lengths = lists.value_lengths().fill_null(0).to_numpy(zero_copy_only=False).tolist()
    structs = lists.flatten()  # only the rows' own frames, whatever the slice
    blobs = structs.flatten()[structs.type.get_field_index("bytes")]
    valid = blobs.is_valid().to_numpy(zero_copy_only=False).tolist()
    _, offsets_buf, data_buf = blobs.buffers()
    wide = pa.types.is_large_binary(blobs.type)
    offsets = np.frombuffer(offsets_buf, np.int64 if wide else np.int32)
    offsets = offsets[blobs.offset : blobs.offset + len(blobs) + 1].tolist()
    data = memoryview(data_buf if data_buf is not None else b"").cast("B")
    flat = 0
    for r, n in enumerate(lengths):
        for k in range(n):
            j = flat + k
            what = png_damage(data[offsets[j] : offsets[j + 1]]) if valid[j] else "no bytes stored"
            if what is not None:
                yield r, k, what
        flat += n
