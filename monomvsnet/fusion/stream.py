"""What lets fusion hold a bounded number of views at once, whatever the number of views of a scan:
a cache of depth maps that reads each map when the pair list needs it (:class:`DepthCache`), and
writers that put the per-view results on disk as they come (:class:`PlyStream` for the points,
:class:`KeptMaskArchive` for the fusion record's masks).
"""

from __future__ import annotations

import bisect
import contextlib
import errno
import os
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO

import numpy as np
import torch

from ..utils.atomic import atomic_open

# The vertex row of the fused PLY: binary little-endian float32 x, y, z and uint8 red, green, blue (the
# rows monomvsnet.data.ply.write_ply writes for a coloured cloud).
VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
# sendfile between these two files is not supported here (not Linux, or the file systems refuse it).
_NO_SENDFILE = {errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EBADF}


class DepthCache:
    """The depth maps that the references of a pair list need, read when first needed and held at most
    ``capacity`` at once, in slots of one tensor allocated at the first read.

    The order of use is known in advance (step k needs ``schedule[k]``), so a full cache drops the map
    whose next use comes last or never (Belady's rule, the fewest reads for the capacity). The capacity is
    raised to the largest step, whose maps must all be in memory together, and lowered to the number of
    views. The slots are allocated once, so a read adds no long-lived allocation among the per-view
    temporaries: with a new allocation per read, the process's peak grew with the number of views.

    Attributes:
        loads: maps read so far (each view at least once; more when the capacity is below the scan).
        max_held: the most maps held at once so far.
    """

    def __init__(self, load: Callable[[int], torch.Tensor], schedule: Sequence[Sequence[int]], capacity: int):
        self.load = load
        self.schedule = [list(step) for step in schedule]
        self.uses: dict[int, list[int]] = {}
        for k, step in enumerate(self.schedule):
            for v in step:
                uses = self.uses.setdefault(v, [])
                if not uses or uses[-1] != k:
                    uses.append(k)
        largest = max((len(set(step)) for step in self.schedule), default=0)
        self.capacity = max(min(capacity, len(self.uses)), largest)
        self.slots: torch.Tensor | None = None  # [capacity, ...] once the first map is read
        self.held: dict[int, int] = {}  # view -> its slot
        self.loads = 0
        self.max_held = 0

    def _next_use(self, view: int, step: int) -> int:
        uses = self.uses.get(view, [])
        i = bisect.bisect_right(uses, step)
        return uses[i] if i < len(uses) else len(self.schedule)

    def step(self, k: int) -> list[torch.Tensor]:
        """The maps of ``schedule[k]``, in its order: views of the slots, valid until the next call."""
        needed = self.schedule[k]
        for v in needed:
            if v in self.held:
                continue
            if len(self.held) < self.capacity:
                slot = len(self.held)
            else:
                spare = [u for u in self.held if u not in needed]
                slot = self.held.pop(max(spare, key=lambda u: self._next_use(u, k)))
            depth = self.load(v)
            if self.slots is None:
                self.slots = depth.new_empty((self.capacity, *depth.shape))
            if depth.shape != self.slots.shape[1:]:
                raise ValueError(
                    f"DepthCache: view {v} is {tuple(depth.shape)}, the first {self.slots.shape[1:]}"
                )
            self.slots[slot].copy_(depth)
            del depth
            self.held[v] = slot
            self.loads += 1
            self.max_held = max(self.max_held, len(self.held))
        return [self.slots[self.held[v]] for v in needed]

    def clear(self) -> None:
        """Drop every map and the slots."""
        self.held.clear()
        self.slots = None


def _copy_file(src: IO[bytes], dst: IO[bytes]) -> None:
    """Append the whole of ``src`` to ``dst`` (both flushed): in the kernel where it can (sendfile, no
    buffer in this process), else through a 1 MiB buffer."""
    size, sent = os.fstat(src.fileno()).st_size, 0
    try:
        while sent < size:
            n = os.sendfile(dst.fileno(), src.fileno(), sent, size - sent)
            if n == 0:
                raise OSError(errno.EIO, f"the points' temporary ended at {sent} of {size} bytes")
            sent += n
    except (AttributeError, OSError) as exc:
        if sent or (isinstance(exc, OSError) and exc.errno not in _NO_SENDFILE):
            raise
        src.seek(0)
        shutil.copyfileobj(src, dst, 1 << 20)


def _naming(path: Path, exc: OSError) -> OSError:
    """``exc`` raised again naming ``path`` (a failed write() names no file, or a nameless temporary)."""
    return type(exc)(exc.errno, exc.strerror, os.fspath(path))


class PlyStream:
    """The fused PLY, written as it comes: each view's vertices go to an unnamed temporary file in the
    PLY's folder (it leaves nothing behind when the process dies), and :meth:`commit` writes the header
    and copies them into the PLY atomically (:func:`monomvsnet.utils.atomic.atomic_open`), once.

    The file equals ``write_ply(path, xyz, rgb)`` of all the vertices byte for byte. What it holds in
    memory is one view's vertices; the disk holds the vertices twice until the commit ends.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.count = 0
        try:
            self.body: IO[bytes] = tempfile.TemporaryFile(dir=self.path.parent)
        except OSError as exc:
            raise _naming(self.path, exc) from exc

    def append(self, xyz: np.ndarray, rgb: np.ndarray) -> None:
        """Add vertices: ``xyz`` [N, 3] (cast to float32), ``rgb`` [N, 3] uint8."""
        rows = np.empty(len(xyz), VERTEX)
        for k, name in enumerate("xyz"):
            rows[name] = xyz[:, k]
        for k, name in enumerate(("red", "green", "blue")):
            rows[name] = rgb[:, k]
        try:
            self.body.write(rows.tobytes())
        except OSError as exc:
            raise _naming(self.path, exc) from exc
        self.count += len(rows)

    def header(self) -> bytes:
        props = "".join(
            f"property {'float' if VERTEX[n].kind == 'f' else 'uchar'} {n}\n" for n in VERTEX.names
        )
        head = f"ply\nformat binary_little_endian 1.0\nelement vertex {self.count}\n"
        return f"{head}{props}end_header\n".encode()

    def commit(self) -> None:
        """Write the PLY (header, then the vertices in the order they were appended)."""
        self.body.flush()
        with atomic_open(self.path, "wb") as f:
            f.write(self.header())
            f.flush()
            _copy_file(self.body, f)

    def close(self) -> None:
        self.body.close()


class KeptMaskArchive:
    """The fusion record's ``{stem}.kept.npz``, written one view at a time into its temporary: the
    arrays (and the file's contents) of ``np.savez_compressed(v00000000=packbits(mask), ..., shape=(H, W))``.

    Used as ``with archive.writing(): archive.add(v, mask) ...``: the file is renamed into place when the
    block ends without error, and the temporary is removed otherwise. A storage failure is an OSError
    naming the file.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.shape: tuple[int, ...] | None = None
        self.zip: zipfile.ZipFile | None = None

    @contextlib.contextmanager
    def writing(self) -> Iterator[KeptMaskArchive]:
        with atomic_open(self.path, "wb") as f:
            # As numpy.savez_compressed: deflate, Zip64 allowed and forced per member.
            with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as self.zip:
                yield self
                self._member("shape", np.array(self.shape or (0, 0), dtype=np.int64))
            self.zip = None

    def _member(self, name: str, array: np.ndarray) -> None:
        assert self.zip is not None, "KeptMaskArchive.add outside writing()"
        try:
            with self.zip.open(name + ".npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, array, allow_pickle=False)
        except OSError as exc:
            raise _naming(self.path, exc) from exc

    def add(self, view: int, mask: np.ndarray) -> None:
        """``mask`` [H, W] bool, the view's kept pixels (one size for all views of a scan)."""
        self.shape = self.shape or mask.shape
        self._member(f"v{view:08d}", np.packbits(mask.reshape(-1)))
