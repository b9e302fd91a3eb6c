"""Atomic, durable writes: a reader sees the old file or the new one, never half of one.

A file is written to a temporary beside its target, flushed to disk (fsync), renamed over
the target, and the folder is flushed so the rename survives a power cut. A set of files
(`atomic_files`) is written whole before any of them is renamed; a folder replaced whole is
`staged_directory` (pipeline/io/outputs.py).

Temporary names carry the host and the process id:
`.<name>.tmp-<host>-<pid>-<random><suffix>` (and `.<name>.staging-…`, `.<name>.old-…` for
folders). Before a writer makes its own temporary for a target it sweeps that target's stale
ones: made on this host by a process that is gone. Another host's temporaries, a live
process's, and names not in this form are never touched, so concurrent runs (and workers on
other machines sharing the folder) never remove each other's files.

Every OS error on the output path (permission, disk full, not a folder, read-only) becomes
an `OutputError`: one line, exit 2. So does a target that is a symlink, FIFO, socket or
device (`refuse_special`): a rename would replace it, and what it stands for (another user's
link, a pipe someone reads, /dev/stdout) is not the pipeline's to replace. It is left as it was.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import socket
import stat
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

from pipeline.io.faults import checkpoint
from pipeline.model.errors import OutputError

HOST = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname()) or "host"
# `<kind>-<host>-<pid>-<random>[suffix]`; tempfile's random part is [a-z0-9_], so the last two
# dash-separated fields are the pid and the random part whatever the host name holds.
_TEMPORARY = re.compile(r"(?P<kind>tmp|staging|old)-(?P<host>[A-Za-z0-9-]+)-(?P<pid>\d+)-[a-z0-9_]+"
                        r"(?:\..*)?", re.DOTALL)
# Errors that only a write raises: whatever path they name, they are about the output.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS}


def _umask_from_proc() -> int | None:
    try:
        status = Path("/proc/self/status").read_text()
    except OSError:
        return None
    found = re.search(r"^Umask:\s*([0-7]+)$", status, re.MULTILINE)
    return int(found[1], 8) if found else None


def _umask_at_import() -> int:
    """Read once, while importing (before the pipeline starts threads), where /proc is absent."""
    mask = _umask_from_proc()
    if mask is None:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


_IMPORT_UMASK = _umask_at_import()


def current_umask() -> int:
    """The process umask, read without changing it (os.umask would, for every thread)."""
    mask = _umask_from_proc()
    return _IMPORT_UMASK if mask is None else mask


def temporary_prefix(target: Path, kind: str) -> str:
    """`.<name>.<kind>-<host>-<pid>-`: the start of every temporary of `target` this process makes."""
    return f".{target.name}.{kind}-{HOST}-{os.getpid()}-"


def output_error(exc: OSError, path: Path, action: str = "write") -> OutputError:
    reason = os.strerror(exc.errno) if exc.errno else str(exc)
    if isinstance(exc, FileExistsError) and Path(path).exists() and not Path(path).is_dir():
        reason = "is a file, not a folder"
    return OutputError(path, None, f"cannot {action}: {reason} (check that --out is a folder you can "
                       "write to, on a disk with free space)")


def special_kind(path: str | Path) -> str | None:
    """'a symlink', 'a FIFO', 'a socket' or 'a device' when `path` is one (not followed), else None."""
    try:
        mode = os.lstat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as exc:
        raise output_error(exc, Path(path)) from None
    if stat.S_ISLNK(mode):
        return "a symlink"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return None


def refuse_special(path: str | Path, *, hint: str = "remove it or choose another path") -> None:
    """Refuse (OutputError, exit 2) an output path that is a symlink, FIFO, socket or device."""
    kind = special_kind(path)
    if kind is not None:
        raise OutputError(path, None, f"is {kind}, not a regular file: refusing to write over it "
                          f"(left as it was; {hint})")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def stale_temporaries(target: Path) -> list[tuple[str, Path]]:
    """(kind, path) of `target`'s temporaries left on this host by processes that are gone."""
    target = Path(target)
    prefix = f".{target.name}."
    try:
        names = [n for n in os.listdir(target.parent) if n.startswith(prefix)]
    except OSError:
        return []
    found = []
    for name in names:
        match = _TEMPORARY.fullmatch(name[len(prefix):])
        if match and match["host"] == HOST and not _pid_alive(int(match["pid"])):
            found.append((match["kind"], target.parent / name))
    return found


def sweep_stale(target: Path) -> None:
    """Remove `target`'s stale temporary files and staging folders (see the module docstring).

    A stale `.old-` folder (a swap killed half way) is rolled back when `target` is missing,
    otherwise emptied of the pipeline's files like any replaced folder."""
    target = Path(target)
    for kind, path in sorted(stale_temporaries(target), key=lambda k: k[0] != "old"):
        with contextlib.suppress(OSError):
            if kind == "tmp":
                path.unlink()
            elif kind == "staging":
                shutil.rmtree(path)
            elif not os.path.lexists(target):
                os.rename(path, target)
            else:
                from pipeline.io.outputs import remove_replaced

                remove_replaced(path)


def _fsync(path: Path, *, directory: bool = False) -> None:
    """Flush a file's data, or a folder's entries, to disk. A file system that cannot sync a
    folder (EINVAL, ENOTSUP) is no error: durability is then what it offers."""
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP):
            raise
    finally:
        os.close(fd)


def _mkdir(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(exc, Path(exc.filename or folder), "create the folder") from None


def _new_temporary(target: Path, suffix: str) -> Path:
    try:
        fd, tmp = tempfile.mkstemp(prefix=temporary_prefix(target, "tmp"), suffix=suffix,
                                   dir=target.parent)
        os.close(fd)
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes 0600; outputs are shared files
    except OSError as exc:
        raise output_error(exc, target) from None
    return Path(tmp)


def _about_output(exc: OSError, paths: Sequence[Path]) -> bool:
    names = {str(p) for p in paths}
    return exc.errno in _WRITE_ERRNOS or str(exc.filename) in names or str(exc.filename2) in names


@contextlib.contextmanager
def atomic_files(targets: Sequence[str | Path], suffix: str = ".tmp") -> Iterator[list[Path]]:
    """Yield a temporary path per target; when the block succeeds, each is flushed to disk and
    renamed over its target, in the order given (so put the file a resumption check reads
    last), then the folders are flushed. When it fails, no target is touched. A target that is
    a symlink, FIFO, socket or device is refused (`refuse_special`), before and at the rename."""
    targets = [Path(t) for t in targets]
    temporaries: list[Path] = []
    for target in targets:
        refuse_special(target)
    try:
        for target in targets:
            _mkdir(target.parent)
            sweep_stale(target)
            temporaries.append(_new_temporary(target, suffix))
        try:
            yield temporaries
        except OSError as exc:
            if _about_output(exc, [*targets, *temporaries]):
                raise output_error(exc, targets[0] if len(targets) == 1 else targets[0].parent) from None
            raise
        for target, tmp in zip(targets, temporaries, strict=True):
            try:
                _fsync(tmp)
            except OSError as exc:
                raise output_error(exc, target) from None
        for target in targets:  # one may have appeared while the block ran
            refuse_special(target)
        for target, tmp in zip(targets, temporaries, strict=True):
            try:
                checkpoint("commit", target.name)
                os.replace(tmp, target)
            except OSError as exc:
                raise output_error(exc, target) from None
        for folder in dict.fromkeys(t.parent for t in targets):
            try:
                _fsync(folder, directory=True)
            except OSError as exc:
                raise output_error(exc, folder) from None
    finally:
        for tmp in temporaries:
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)

@contextlib.contextmanager
def atomic_path(target: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside `target`; rename it over `target` on success (durably).

    `suffix` lets writers that pick a format from the name (PyAV) see the right one.
    """
    with atomic_files([target], suffix) as (tmp,):
        yield tmp


def write_text_atomic(target: str | Path, text: str) -> None:
    with atomic_path(target) as tmp:
        tmp.write_text(text)


def staged_directory(target: str | Path, *, command: str, inputs: Sequence[str | Path | None] = (),
                     hint: str = "") -> contextlib.AbstractContextManager[Path]:
    """Yield an empty staging folder; on success it replaces `target` whole, marked as made by
    `command`. Refuses (OutputError) a `target` that is a file, holds an input, or holds files
    the pipeline did not write; see pipeline/io/outputs.py."""
    from pipeline.io.outputs import staged_directory as staged

    return staged(target, command=command, inputs=inputs, hint=hint)
