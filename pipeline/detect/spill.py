"""Chunk results kept on disk, so a long recording's detections are never all in memory.

`SpilledChunks` is a sequence of `ChunkResult`s saved as one .npz file each in a
private folder beside the recording (under --out), loaded back one at a time; the
merge and the writers walk it chunk by chunk. The folder's name carries the host
and process id: a detect run removes the folders of its own kind left by killed
processes on this host (and only those), never a live run's.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import tempfile
import weakref
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import overload

import numpy as np

from pipeline.detect.chunks import ChunkResult, ChunkSpec
from pipeline.detect.search import SearchStats
from pipeline.detect.video import DecodeDamage

KIND = "detect-chunks"
_STATS = ("frames", "full_passes", "roi_passes", "tiles", "reused")


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname()) or "host"


def _pattern(stem: str) -> re.Pattern[str]:
    return re.compile(rf"\.{re.escape(stem)}\.{KIND}\.(\d+)@([A-Za-z0-9_-]+)\.")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale(folder: Path, stem: str) -> list[Path]:
    """Remove spill folders for `stem` in `folder` left by processes of this host that are gone."""
    removed = []
    pattern, host = _pattern(stem), _host()
    for path in Path(folder).glob(f".{stem}.{KIND}.*"):
        match = pattern.match(path.name)
        if match and path.is_dir() and match.group(2) == host and not _alive(int(match.group(1))):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


class SpilledChunks(Sequence[ChunkResult]):
    """Append-only, on-disk sequence of chunk results (about 100 bytes per detection)."""

    def __init__(self, folder: str | Path, stem: str) -> None:
        folder = Path(folder)
        sweep_stale(folder, stem)
        self.path = Path(tempfile.mkdtemp(prefix=f".{stem}.{KIND}.{os.getpid()}@{_host()}.", dir=folder))
        self._count = 0
        self._cache: dict[int, ChunkResult] = {}
        self._cleanup = weakref.finalize(self, shutil.rmtree, str(self.path), True)

    def append(self, chunk: ChunkResult) -> None:
        s = chunk.spec
        np.savez(self.path / f"{self._count:06d}.npz",
                 spec=np.array([s.index, s.start_frame, s.stop_frame, s.start_ns, s.stop_ns], np.int64),
                 stats=np.array([getattr(chunk.stats, k) for k in _STATS], np.int64),
                 undecodable=np.array(chunk.damage.undecodable, np.int64),
                 concealed=np.array(chunk.damage.concealed, np.int64),
                 times_ns=chunk.times_ns, frames=chunk.frames, ids=chunk.ids, hamming=chunk.hamming,
                 values=chunk.values)
        self._count += 1

    def __len__(self) -> int:
        return self._count

    @overload
    def __getitem__(self, k: int) -> ChunkResult: ...

    @overload
    def __getitem__(self, k: slice) -> Sequence[ChunkResult]: ...

    def __getitem__(self, k: int | slice) -> ChunkResult | Sequence[ChunkResult]:
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(self._count))]
        if k < 0:
            k += self._count
        if not 0 <= k < self._count:
            raise IndexError(k)
        if k not in self._cache:
            self._cache = {j: c for j, c in self._cache.items() if j == k - 1}  # at most two
            with np.load(self.path / f"{k:06d}.npz") as data:
                spec, stats = data["spec"].tolist(), data["stats"].tolist()
                self._cache[k] = ChunkResult(
                    ChunkSpec(*spec), data["times_ns"], data["frames"], data["ids"], data["hamming"],
                    data["values"], SearchStats(**dict(zip(_STATS, stats, strict=True))),
                    DecodeDamage(data["undecodable"].tolist(), data["concealed"].tolist()))
        return self._cache[k]

    def __iter__(self) -> Iterator[ChunkResult]:
        for k in range(self._count):
            yield self[k]

    def close(self) -> None:
        """Remove the folder (also done when the sequence is garbage collected, or at exit)."""
        self._cache = {}
        with contextlib.suppress(OSError):
            self._cleanup()
