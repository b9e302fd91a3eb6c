"""Command lines the pipeline prints for a person to paste: each runs as printed.

The commands live beside the running interpreter (`.venv/bin/` in the project), which
is usually not on PATH, so a hint names the program by the path that works from the
current folder: `pipeline` when PATH finds this very file, else the path relative to
the current folder when it lies below it (`.venv/bin/pipeline`), else the absolute path.
Arguments are quoted for a POSIX shell; SQL goes in double quotes so its single-quoted
strings stay readable.
"""

from __future__ import annotations

import os
import shlex
import shutil
import sys
from pathlib import Path

_SAFE_IN_DOUBLE_QUOTES = set('"$`\\!')


def program(name: str) -> list[str]:
    """argv prefix that runs this installation's `name` (`pipeline`, `rerun`) from here."""
    beside = Path(sys.executable).parent / name
    if beside.exists():
        found = shutil.which(name)
        if found and os.path.samefile(found, beside):
            return [name]
        return [shown_path(beside)]
    if name == "pipeline":  # not installed as a script: the module still runs
        return [shown_path(Path(sys.executable)), "-m", "pipeline.cli"]
    return [name]


def shown_path(path: str | Path) -> str:
    """A path as given when relative; relative to the current folder when below it."""
    path = Path(path)
    if not path.is_absolute():
        return str(path)
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def quote(arg: str) -> str:
    """Shell quoting; double quotes when the argument has spaces or single quotes only."""
    if arg and shlex.quote(arg) == arg:
        return arg
    if not set(arg) & _SAFE_IN_DOUBLE_QUOTES:
        return f'"{arg}"'
    return shlex.quote(arg)


def has_display() -> bool:
    """Whether a native window can open here (macOS and Windows always; elsewhere X11 or Wayland)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def command(name: str, *args: str | Path) -> str:
    """A pasteable command line: `command("pipeline", "query", "select 1")`."""
    words = [*program(name), *(shown_path(a) if isinstance(a, Path) else a for a in args)]
    return " ".join(quote(w) for w in words)


def viewer(recording: Path, review_args: list[str | Path]) -> str:
    """How to look at a Rerun recording from here: the native viewer when there is a
    display (its gRPC server bound to loopback), else `pipeline review ARGS --serve`,
    which serves the web viewer on 127.0.0.1 and prints the URL."""
    if has_display():
        return command("rerun", "--bind", "127.0.0.1", recording)
    return command("pipeline", "review", *review_args, "--serve")


def participant_queries(participant: str, out: Path, views: set[str]) -> list[tuple[str, str]]:
    """(what it shows, command) for a participant's tables after `pipeline run`."""
    hints = [("list the tables", command("pipeline", "query", "--tables", "--out", out))]
    who = "participant = " + "'" + participant.replace("'", "''") + "'"
    if "actions" in views:
        hints.append(("segmented steps", command(
            "pipeline", "query", "select task, step, action, t_start, t_end, confidence, flags "
            f"from actions where {who} order by task, step", "--out", out)))
    if "predictions" in views:
        hints.append(("accuracy per method", command(
            "pipeline", "query", "select method, avg(accuracy) as mean_accuracy from predictions "
            f"where {who} group by method order by mean_accuracy desc", "--out", out)))
    return hints
