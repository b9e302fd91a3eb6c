"""Where `pipeline query --csv/--parquet FILE` may write: the checks before an export.

An export goes to a path the user names, anywhere, so it gets the output guard's rules:

- `-` is standard output (Parquet only when that is not a terminal: binary on a screen);
- a symlink, FIFO, socket or device at the path is refused and left as it was (a rename
  would replace the link or pipe; `/dev/stdout` is such a link): `refuse_special`;
- an existing file is replaced only when it is an earlier export of this command, or with
  `--force`: an MCAP, a stage's table, a user's file are not the export's to replace.

How an earlier export is recognised: a Parquet export carries the key `pipeline.query` in its
key-value metadata (pipeline tables carry `provenance` instead, so they are not mistaken for
one). CSV has no place for metadata, so a CSV export leaves a record beside it,
`.<name>.query.json`, holding the SHA-256 and size of the bytes it wrote: the file is an
earlier export while it still has exactly those bytes (a user's edit, or another file moved
there, makes it someone else's). The record and the export are renamed into place together
(`atomic_files`, the export last), so a kill leaves the old pair or a record naming other
bytes, which only ever refuses more.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

import pipeline
from pipeline.io.atomic import atomic_files, atomic_path, refuse_special
from pipeline.model.errors import OutputError

STDOUT = "-"
PARQUET_KEY = b"pipeline.query"
COMMAND = "pipeline query"


def is_stdout(target: str | Path | None) -> bool:
    return target is not None and str(target) == STDOUT


def record_path(target: Path) -> Path:
    """The record beside a CSV export: `.<name>.query.json`."""
    return target.parent / f".{target.name}.query.json"


def describe(*, sql: str, out: Path, kind: str) -> dict[str, Any]:
    """What an export records about itself."""
    return {"command": COMMAND, "format": kind, "sql": sql, "out": str(out), "version": pipeline.__version__}


def parquet_metadata(record: dict[str, Any]) -> dict[bytes, bytes]:
    return {PARQUET_KEY: json.dumps(record, sort_keys=True).encode()}


@contextlib.contextmanager
def _open_regular(path: Path) -> Iterator[Any]:
    """`path` opened for reading only if it is a regular file now (no link followed, no FIFO
    waited on): what was checked is what is read."""
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(f"{path} is not a regular file")
        handle = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    with handle:
        yield handle


def _digest(path: Path) -> tuple[str, int]:
    sha, size = hashlib.sha256(), 0
    with _open_regular(path) as handle:
        while chunk := handle.read(1 << 20):
            sha.update(chunk)
            size += len(chunk)
    return sha.hexdigest(), size


def _is_parquet_export(target: Path) -> bool:
    try:
        with _open_regular(target) as handle:
            metadata = pq.read_metadata(handle).metadata or {}
    except (OSError, pa.ArrowException):
        return False
    try:
        return json.loads(metadata.get(PARQUET_KEY, b"{}")).get("command") == COMMAND
    except (ValueError, AttributeError):
        return False


def _is_csv_export(target: Path) -> bool:
    try:
        with _open_regular(record_path(target)) as handle:
            record = json.loads(handle.read(1 << 16))
        if not isinstance(record, dict) or record.get("command") != COMMAND:
            return False
        return _digest(target) == (record.get("sha256"), record.get("size"))
    except (OSError, ValueError):
        return False


def is_own_export(target: Path) -> bool:
    """Whether the regular file at `target` is an earlier export of `pipeline query`."""
    return _is_parquet_export(target) or _is_csv_export(target)


def check_target(target: Path, *, force: bool) -> None:
    """Refuse (OutputError, exit 2) a path an export may not write; see the module docstring."""
    refuse_special(target)
    if target.is_dir():
        raise OutputError(target, None, "is a folder: give the export a file name")
    if target.exists() and not force and not is_own_export(target):
        raise OutputError(target, None, "exists and is not an earlier export of `pipeline query`: "
                          "left as it was (pass --force to replace it, or choose another path)")


@contextlib.contextmanager
def export_path(target: Path, *, as_csv: bool, record: dict[str, Any], force: bool) -> Iterator[Path]:
    """Check `target`, then yield a temporary to write the export to; on success it replaces
    `target` (with its record, for CSV). On failure nothing at `target` changes."""
    check_target(target, force=force)
    suffix = target.suffix or ".tmp"
    if not as_csv:
        with atomic_path(target, suffix=suffix) as tmp:
            yield tmp
        return
    with atomic_files([record_path(target), target], suffix=suffix) as (record_tmp, tmp):
        yield tmp
        digest, size = _digest(tmp)
        record_tmp.write_text(json.dumps({**record, "file": target.name, "sha256": digest,
                                          "size": size}, indent=1, sort_keys=True) + "\n")
