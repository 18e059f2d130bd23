"""Files left by a killed writer: tell them apart, read them, and clear their HDF5 write flags.

The trajectory is written in HDF5's single-writer/multiple-reader (SWMR) mode
(:mod:`fluidbed_mpi.io.writer`), so after a SIGKILL the file on disk is a valid HDF5 file and
every flushed frame is in it. What the kill leaves behind is HDF5's "open for writing" flags in
the superblock (byte 11 of a version 2/3 superblock, covered by the superblock's checksum).

* Reading: plain ``h5py.File(path)`` refuses such a file ("file is already open for write");
  :func:`_open_h5_read` then falls back to an SWMR read
  (``h5py.File(path, "r", libver="latest", swmr=True)``), which accepts it.
* Telling a running writer from a killed one: the writer records its PID and host in the file
  (``writer_pid``, ``writer_host``); :func:`writer_state` checks whether that process is alive.
* Resuming: the writer reopens the file for appending, which HDF5 refuses while the flags are
  set. :func:`_clear_write_flags` clears them as ``h5clear -s`` would (the HDF5 tools are not a
  dependency), after checking the superblock's checksum (Jenkins' lookup3, re-implemented in
  :func:`_lookup3`) so that a file this code does not understand is left untouched; the writer
  calls it only after :func:`_writer_alive` has said that no writer runs.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any

import h5py

from ..errors import InputError

__all__ = ["writer_state"]


def _lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 ``hashlittle``: HDF5's metadata checksum (H5_checksum_lookup3)."""
    mask = 0xFFFFFFFF

    def rot(x: int, k: int) -> int:
        return ((x << k) | (x >> (32 - k))) & mask

    n = len(data)
    a = b = c = (0xDEADBEEF + n + initval) & mask
    i = 0
    while n > 12:
        a = (a + int.from_bytes(data[i:i + 4], "little")) & mask
        b = (b + int.from_bytes(data[i + 4:i + 8], "little")) & mask
        c = (c + int.from_bytes(data[i + 8:i + 12], "little")) & mask
        a = (a - c) & mask; a ^= rot(c, 4); c = (c + b) & mask    # noqa: E702
        b = (b - a) & mask; b ^= rot(a, 6); a = (a + c) & mask    # noqa: E702
        c = (c - b) & mask; c ^= rot(b, 8); b = (b + a) & mask    # noqa: E702
        a = (a - c) & mask; a ^= rot(c, 16); c = (c + b) & mask   # noqa: E702
        b = (b - a) & mask; b ^= rot(a, 19); a = (a + c) & mask   # noqa: E702
        c = (c - b) & mask; c ^= rot(b, 4); b = (b + a) & mask    # noqa: E702
        n -= 12
        i += 12
    if n == 0:
        return c
    tail = data[i:] + bytes(12 - n)
    a = (a + int.from_bytes(tail[0:4], "little")) & mask
    b = (b + int.from_bytes(tail[4:8], "little")) & mask
    c = (c + int.from_bytes(tail[8:12], "little")) & mask
    c ^= b; c = (c - rot(b, 14)) & mask   # noqa: E702
    a ^= c; a = (a - rot(c, 11)) & mask   # noqa: E702
    b ^= a; b = (b - rot(a, 25)) & mask   # noqa: E702
    c ^= b; c = (c - rot(b, 16)) & mask   # noqa: E702
    a ^= c; a = (a - rot(c, 4)) & mask    # noqa: E702
    b ^= a; b = (b - rot(a, 14)) & mask   # noqa: E702
    c ^= b; c = (c - rot(b, 24)) & mask   # noqa: E702
    return c


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _superblock(path: Path) -> tuple[bytearray, int] | None:
    """(superblock bytes, flags offset) of a version 2/3 superblock at offset 0, else None."""
    with open(path, "rb") as fh:
        head = fh.read(12)
        if len(head) < 12 or head[:8] != _HDF5_SIGNATURE or head[8] not in (2, 3):
            return None
        size = 12 + 4 * head[9] + 4  # fixed part, 4 addresses, checksum
        fh.seek(0)
        sb = bytearray(fh.read(size))
    if len(sb) != size:
        return None
    return sb, 11


def _write_flags(path: Path) -> int:
    """HDF5's file consistency flags (0 = closed cleanly; nonzero = open for write, or killed)."""
    sb = _superblock(path)
    return 0 if sb is None else sb[0][sb[1]]


def _clear_write_flags(path: Path) -> None:
    """Clear the superblock's "open for (SWMR) write" flags left by a killed writer.

    Equivalent to ``h5clear -s``. The stored checksum is verified before anything is written, so
    a file this code does not understand is left untouched.
    """
    sb_info = _superblock(path)
    if sb_info is None:
        raise InputError(f"{path}: cannot clear the HDF5 write flags: superblock version is not "
                         "2 or 3 at offset 0 (not a file written by this code)")
    sb, off = sb_info
    stored = int.from_bytes(sb[-4:], "little")
    if _lookup3(bytes(sb[:-4])) != stored:
        raise InputError(f"{path}: cannot clear the HDF5 write flags: superblock checksum does "
                         "not verify (file damaged?); use h5clear -s if you trust the file")
    sb[off] = 0
    sb[-4:] = _lookup3(bytes(sb[:-4])).to_bytes(4, "little")
    with open(path, "r+b") as fh:
        fh.write(sb)
        fh.flush()
        os.fsync(fh.fileno())


def _writer_alive(attrs: Any) -> int | None:
    """PID of the process that wrote the file, if it is still running on this host."""
    pid, host = attrs.get("writer_pid"), attrs.get("writer_host")
    if pid is None or host != socket.gethostname() or int(pid) == os.getpid():
        return None
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        return int(pid)
    return int(pid)



def writer_state(path: str | os.PathLike[str], attrs: Any) -> str:
    """What became of the process that wrote a trajectory: one of

    * ``"closed"``: the file was closed cleanly (no HDF5 write flags);
    * ``"alive"``: flags set and the writer (``writer_pid`` on ``writer_host``) still runs
      here (or is this process);
    * ``"killed"``: flags set and the writer is gone from this host (SIGKILL, a crash, a node
      lost by the scheduler): every flushed frame is in the file, `fluidbed resume` continues it;
    * ``"unknown"``: flags set and the writer ran on another host (or recorded no PID), so
      whether it still runs cannot be told from here.

    ``attrs``: the file's root attributes (``Trajectory.attrs``). A PID reused by an unrelated
    process since the kill reads as ``"alive"``, the safe side: resume refuses then, too.
    """
    if _write_flags(Path(path)) == 0:
        return "closed"
    pid, host = attrs.get("writer_pid"), attrs.get("writer_host")
    if pid is None or host != socket.gethostname():
        return "unknown"
    if int(pid) == os.getpid():
        return "alive"
    return "alive" if _writer_alive(attrs) is not None else "killed"


# --------------------------------------------------------------------------------------------
# Reading a file whose writer runs or was killed


def _open_h5_read(path: str | os.PathLike[str], what: str) -> h5py.File:
    """Open an HDF5 file read-only, also one whose SWMR writer is running or was killed."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} {str(p)!r}: no such file")
    if not p.is_file():
        raise InputError(f"{what} {str(p)!r}: not a file")
    if not h5py.is_hdf5(p):
        raise InputError(f"{what} {str(p)!r}: not an HDF5 file")
    try:
        return h5py.File(p, "r")
    except OSError as first:
        try:
            # A running or killed SWMR writer leaves the write flags set; an SWMR reader
            # accepts that (the file is consistent by construction).
            return h5py.File(p, "r", libver="latest", swmr=True)
        except OSError:
            raise InputError(f"{what} {str(p)!r}: cannot be opened by HDF5: {first}") from None

