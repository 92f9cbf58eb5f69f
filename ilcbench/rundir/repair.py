"""Repairing the ``trials.h5`` of a killed run, so that ordinary readers open it.

HDF5 marks a file open for (SWMR) writing in its superblock's *file consistency flags* and
clears them on close. A process killed inside a write leaves them set: the data up to the
last flush is consistent (that is what SWMR guarantees), but ``h5py.File(path, "r")``, h5dump
and pandas refuse the file ("file is already open for write"), and only SWMR readers, which
retry for a long time on a damaged file, would open it. Once the writer is known to be gone,
:func:`clear_write_flags` does what ``h5clear -s`` does: it zeroes the flags and rewrites the
superblock's checksum (Jenkins' lookup3, HDF5's ``H5_checksum_lookup3``).
"""

from __future__ import annotations

import os
from pathlib import Path

SIGNATURE = b"\x89HDF\r\n\x1a\n"
M32 = 0xFFFFFFFF


def _rot(x: int, k: int) -> int:
    return ((x << k) | (x >> (32 - k))) & M32


def lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 ``hashlittle``, byte order as HDF5 reads it."""
    a = b = c = (0xDEADBEEF + len(data) + initval) & M32
    i = 0
    while len(data) - i > 12:
        a = (a + int.from_bytes(data[i:i + 4], "little")) & M32
        b = (b + int.from_bytes(data[i + 4:i + 8], "little")) & M32
        c = (c + int.from_bytes(data[i + 8:i + 12], "little")) & M32
        for shift_ac, shift_ba, shift_cb in ((4, 6, 8), (16, 19, 4)):      # mix(a, b, c)
            a = (a - c) & M32
            a ^= _rot(c, shift_ac)
            c = (c + b) & M32
            b = (b - a) & M32
            b ^= _rot(a, shift_ba)
            a = (a + c) & M32
            c = (c - b) & M32
            c ^= _rot(b, shift_cb)
            b = (b + a) & M32
        i += 12
    tail = data[i:]
    if not tail:
        return c
    tail = tail + bytes(12 - len(tail))
    a = (a + int.from_bytes(tail[0:4], "little")) & M32
    b = (b + int.from_bytes(tail[4:8], "little")) & M32
    c = (c + int.from_bytes(tail[8:12], "little")) & M32
    for x, y, k in (("c", "b", 14), ("a", "c", 11), ("b", "a", 25), ("c", "b", 16),
                    ("a", "c", 4), ("b", "a", 14), ("c", "b", 24)):          # final(a, b, c)
        regs = {"a": a, "b": b, "c": c}
        regs[x] = ((regs[x] ^ regs[y]) - _rot(regs[y], k)) & M32
        a, b, c = regs["a"], regs["b"], regs["c"]
    return c


def write_flags(path: str | Path) -> int | None:
    """The superblock's consistency flags (0: closed cleanly), or None if this is not an
    HDF5 file with a version 2/3 superblock at offset 0."""
    with open(path, "rb") as fh:
        head = fh.read(12)
    if len(head) < 12 or head[:8] != SIGNATURE or head[8] not in (2, 3):
        return None
    return head[11]


def clear_write_flags(path: str | Path) -> bool:
    """Zero the flags of a superblock v2/v3 and fix its checksum; True if it changed."""
    with open(path, "r+b") as fh:
        head = fh.read(12)
        if len(head) < 12 or head[:8] != SIGNATURE or head[8] not in (2, 3) or head[11] == 0:
            return False
        size = 12 + 4 * head[9] + 4                 # 4 addresses, then the checksum
        fh.seek(0)
        block = bytearray(fh.read(size))
        if len(block) < size or lookup3(bytes(block[:-4])) != \
                int.from_bytes(block[-4:], "little"):
            return False                            # not a superblock we can vouch for
        block[11] = 0
        block[-4:] = lookup3(bytes(block[:-4])).to_bytes(4, "little")
        fh.seek(0)
        fh.write(block)
        fh.flush()
        os.fsync(fh.fileno())
    return True
