"""A run's scratch folder under --out: `OUT/.scratch/<kind>-<host>-<pid>-<random>/`.

Dask puts its scratch space and lock files in the system temp folder unless told otherwise;
that folder is shared by every user of the machine, and Dask opens its `global.lock` there
following symlinks, so another user's planted link would have it truncate a file it points
at. `study run` gives the `LocalCluster` it starts one of these folders instead (made 0700,
by this process, below --out), removes it after the run and, before making its own, sweeps the
ones left on this host by runs that are gone (killed): the same rule as the atomic writers'
temporaries (pipeline/io/atomic.py), so concurrent runs on one --out never remove each
other's. Nothing is followed: a symlink at `OUT/.scratch` is refused, one in the folder is
removed as a link, and `shutil.rmtree` does not descend through links.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from pipeline.io.atomic import HOST, _pid_alive, output_error, special_kind
from pipeline.model.errors import OutputError

SCRATCH_DIR = ".scratch"
_RUN = re.compile(r"(?P<kind>[a-z]+)-(?P<host>[A-Za-z0-9-]+)-(?P<pid>\d+)-[a-z0-9_]+")


def _refuse_unusable(folder: Path) -> None:
    kind = special_kind(folder)
    if kind is None and folder.exists() and not folder.is_dir():
        kind = "a file"
    if kind is not None:
        raise OutputError(folder, None, f"is {kind}, not a folder: the run's scratch folder must be "
                          "one it can make (left as it was; remove it)")


def sweep_scratch(out: Path) -> list[Path]:
    """Remove OUT/.scratch's run folders left on this host by processes that are gone."""
    folder = Path(out) / SCRATCH_DIR
    _refuse_unusable(folder)
    try:
        names = os.listdir(folder)
    except (FileNotFoundError, NotADirectoryError):
        return []
    except OSError as exc:
        raise output_error(exc, folder, "read the folder") from None
    swept = []
    for name in names:
        match = _RUN.fullmatch(name)
        if not match or match["host"] != HOST or _pid_alive(int(match["pid"])):
            continue
        path = folder / name
        with contextlib.suppress(OSError):
            if path.is_symlink() or not path.is_dir():
                path.unlink()
            else:
                shutil.rmtree(path)
            swept.append(path)
    return swept


@contextlib.contextmanager
def run_scratch(out: str | Path, *, kind: str = "study") -> Iterator[Path]:
    """Yield a new, empty scratch folder of this run below OUT/.scratch; removed afterwards
    (with OUT/.scratch when no other run's folder is left in it)."""
    folder = Path(out) / SCRATCH_DIR
    sweep_scratch(out)
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(FileExistsError):
            folder.mkdir(mode=0o700)
        _refuse_unusable(folder)  # it may have been replaced meanwhile
        path = Path(tempfile.mkdtemp(prefix=f"{kind}-{HOST}-{os.getpid()}-", dir=folder))
    except OSError as exc:
        raise output_error(exc, Path(exc.filename or folder), "create the folder") from None
    try:
        yield path
    finally:
        with contextlib.suppress(OSError):
            shutil.rmtree(path)
        with contextlib.suppress(OSError):  # not empty: another run's, still going
            folder.rmdir()
