"""Generated blocks of a Markdown page: what `make bench` and `make accuracy` write into
docs/performance.md from their own run, between `<!-- begin: NAME -->` and `<!-- end: NAME -->`.

Only the block is rewritten; every byte outside it (the hand-written prose) stays. A page whose
markers are missing, duplicated or out of order is refused (InputError) rather than guessed at.
A block starts with the run it comes from (date in UTC, the machine, the command) and holds
Markdown tables that `parse_table` reads back.
"""

from __future__ import annotations

import os
import re
import shlex
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from pipeline.io.atomic import write_text_atomic
from pipeline.model.errors import InputError


def begin_marker(name: str) -> str:
    return f"<!-- begin: {name} -->"


def end_marker(name: str) -> str:
    return f"<!-- end: {name} -->"


def _marker_line(text: str, marker: str, page: str | Path) -> int:
    """Offset of the one line that is exactly `marker`; InputError if none or several."""
    lines = [m.start() for m in re.finditer(rf"^{re.escape(marker)}[ \t]*\r?$", text, re.MULTILINE)]
    if not lines:
        raise InputError(page, None, f"no line `{marker}`: the generated block needs its begin and "
                                     "end markers, each on a line of its own")
    if len(lines) > 1:
        numbers = ", ".join(str(text.count("\n", 0, at) + 1) for at in lines)
        raise InputError(page, f"lines {numbers}", f"`{marker}` appears {len(lines)} times: "
                                                   "a page holds each generated block once")
    return lines[0]


def _span(text: str, name: str, page: str | Path) -> tuple[int, int]:
    """(end of the begin marker's line, start of the end marker's line)."""
    begin = _marker_line(text, begin_marker(name), page)
    end = _marker_line(text, end_marker(name), page)
    if end < begin:
        raise InputError(page, f"line {text.count(chr(10), 0, end) + 1}",
                         f"`{end_marker(name)}` comes before `{begin_marker(name)}`")
    inner = text.index("\n", begin) + 1
    return inner, end


def block(text: str, name: str, *, page: str | Path = "page") -> str:
    """The text between the markers (without them)."""
    inner, end = _span(text, name, page)
    return text[inner:end]


def replace_block(text: str, name: str, body: str, *, page: str | Path = "page") -> str:
    """`text` with the block's content replaced by `body`; everything else byte-identical."""
    inner, end = _span(text, name, page)
    return text[:inner] + body.rstrip("\n") + "\n" + text[end:]


def read_page(page: Path, name: str) -> str:
    """The page's text, checked to hold the block once (call before a long run: fail early)."""
    try:
        with page.open(encoding="utf-8", newline="") as handle:  # newline="": CRLF lines stay CRLF
            text = handle.read()
    except OSError as exc:
        raise InputError(page, None, f"cannot read the page ({exc.strerror})") from None
    _span(text, name, page)
    return text


def write_block(page: Path, name: str, body: str) -> None:
    """Rewrite the block on `page` (read afresh, so edits made meanwhile outside it stay), atomically."""
    write_text_atomic(page, replace_block(read_page(page, name), name, body, page=page))


@dataclass(frozen=True)
class RunInfo:
    """Where a block's figures come from."""

    date: str      # "2026-12-14 01:43–01:49 UTC"
    machine: str   # "2 cores, AMD EPYC, load average 1.62 1.50 1.40 at start"
    command: str   # "make bench"

    def lines(self) -> list[str]:
        return [f"- date: {self.date}", f"- machine: {self.machine}", f"- command: `{self.command}`"]


_RUN_LINE = re.compile(r"^- (date|machine|command): (.+)$")
DATE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d(?:–(?:\d{4}-\d\d-\d\d )?\d\d:\d\d)? UTC$")
MACHINE = re.compile(r"^\d+ cores?, .+, load average .+$")


def parse_run(lines: Sequence[str], *, page: str | Path = "page") -> RunInfo:
    """The three `- key: value` lines of `RunInfo.lines`, checked."""
    found = {}
    for line in lines:
        match = _RUN_LINE.match(line)
        if not match or match.group(1) in found:
            raise InputError(page, None, f"expected `- date: …`, `- machine: …`, `- command: `…``, "
                                         f"got {line!r}")
        found[match.group(1)] = match.group(2)
    if set(found) != {"date", "machine", "command"}:
        raise InputError(page, None, f"a run needs date, machine and command, got {sorted(found)}")
    if not DATE.match(found["date"]):
        raise InputError(page, None, f"date {found['date']!r} is not `YYYY-MM-DD HH:MM[–HH:MM] UTC`")
    if not MACHINE.match(found["machine"]):
        raise InputError(page, None, f"machine {found['machine']!r} is not `N cores, CPU, load average …`")
    command = found["command"]
    if not (len(command) > 2 and command[0] == command[-1] == "`"):
        raise InputError(page, None, f"command {command!r} is not in backquotes")
    return RunInfo(found["date"], found["machine"], command[1:-1])


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("model name", "Model", "Processor") and value.strip():
                return re.sub(r"\s+", " ", value.strip())
    except OSError:
        pass
    return "CPU model unknown"


def machine() -> str:
    """This machine now: cores, CPU model (from /proc/cpuinfo), the load average (1, 5, 15 min)."""
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    return f"{os.cpu_count() or 1} cores, {cpu_model()}, load average {load} at start"


def date_range(start: datetime, end: datetime) -> str:
    start, end = start.astimezone(UTC), end.astimezone(UTC)
    tail = end.strftime("%H:%M") if end.date() == start.date() else end.strftime("%Y-%m-%d %H:%M")
    return f"{start:%Y-%m-%d %H:%M}–{tail} UTC"


def command_line(program: Sequence[str], argv: Sequence[str], *, make_target: str | None = None,
                 settings: Sequence[str] = ()) -> str:
    """`make TARGET` when make ran this (and `make_target` is given), else the program and its
    arguments; prefixed with the environment variables named in `settings` (or starting with a
    name ending in `_`) that are set: the run's settings."""
    chosen = [f"{k}={shlex.quote(v)}" for k, v in sorted(os.environ.items())
              if any(k == s or (s.endswith("_") and k.startswith(s)) for s in settings)]
    if make_target and os.environ.get("MAKELEVEL"):
        base = [f"make {make_target}"]
    else:
        base = [*program, *map(shlex.quote, argv)]
    return " ".join([*chosen, *base])


def now() -> datetime:
    return datetime.now(UTC)


def _escape(cell: str) -> str:
    return cell.replace("|", r"\|").replace("\n", " ")


def markdown_table(columns: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(map(_escape, columns)) + " |", "|" + "---|" * len(columns)]
    for cells in rows:
        if len(cells) != len(columns):
            raise ValueError(f"{len(cells)} cells for {len(columns)} columns: {cells}")
        lines.append("| " + " | ".join(_escape(c) for c in cells) + " |")
    return lines


def _cells(line: str) -> list[str]:
    inner = line.strip()
    if not (inner.startswith("|") and inner.endswith("|") and len(inner) > 1):
        raise ValueError(f"not a table row: {line!r}")
    return [c.strip().replace(r"\|", "|") for c in re.split(r"(?<!\\)\|", inner[1:-1])]


def parse_table(lines: Sequence[str], *, page: str | Path = "page") -> tuple[list[str], list[list[str]]]:
    """(columns, rows of cells) of a table `markdown_table` wrote."""
    try:
        columns = _cells(lines[0])
        if lines[1] != "|" + "---|" * len(columns):
            raise ValueError(f"not the table's rule: {lines[1]!r}")
        rows = [_cells(line) for line in lines[2:]]
    except (IndexError, ValueError) as exc:
        raise InputError(page, None, f"not a generated table: {exc}") from None
    for cells in rows:
        if len(cells) != len(columns):
            raise InputError(page, None, f"{len(cells)} cells for {len(columns)} columns: {cells}")
    return columns, rows


def number(value: float) -> str:
    """Three significant digits, thousands with separators (no exponent for large figures)."""
    if abs(value) >= 999.5:
        return f"{value:,.0f}"
    return f"{value:.3g}"


def parse_number(cell: str) -> float:
    return float(cell.replace(",", ""))
