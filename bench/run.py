"""`make bench`: every benchmark module's rows, with ratios to baselines measured in the same run.

Machines here are shared and noisy: read the ratios, not only the absolute figures.

Besides printing them, the run writes its rows into docs/performance.md, between
`<!-- begin: make bench -->` and `<!-- end: make bench -->`: one section per module, each with
the date, the machine and the command of the run it comes from. A run of some modules
(`bench/run.py detect`) rewrites only their sections. Nothing is written unless every module
that ran finished (`--no-write`: print only).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("CI", "1")  # keeps Rerun (review bench) from sending usage data

from pipeline.io import doc_blocks  # noqa: E402
from pipeline.model.errors import InputError, OutputError  # noqa: E402

# One line per benchmark module: its run() returns rows (bench.common.row).
MODULES = [
    "bench.bench_transfer",
    "bench.bench_figures",
    "bench.bench_render",
    "bench.bench_ingest",
    "bench.bench_detect",
    "bench.bench_review",
    "bench.bench_study",
    "bench.bench_run",
    "bench.bench_cli",
    "bench.bench_query",
]
PAGE = ROOT / "docs" / "performance.md"
BLOCK = "make bench"
COLUMNS = ("benchmark", "value", "unit", "target", "ratio", "baseline")
NOTE = ("<!-- Written by `make bench` (bench/run.py) from its own run: edit the prose outside the "
        "begin/end markers only. -->")
# Environment variables that change what a module measures: recorded with the command.
SETTINGS = ("BENCH_", "STUDY_DATA")


@dataclass(frozen=True)
class Section:
    """One module's rows from one run."""

    module: str   # "detect" for bench.bench_detect
    run: doc_blocks.RunInfo
    rows: list[dict[str, Any]]


def short_name(module: str) -> str:
    return module.rpartition(".")[2].removeprefix("bench_")


def cells(r: dict[str, Any]) -> list[str]:
    ratio = r.get("ratio")
    return [r["name"], doc_blocks.number(r["value"]), r["unit"], r.get("target") or "",
            f"{doc_blocks.number(ratio)}×" if ratio is not None else "", r.get("baseline") or ""]


def render_section(section: Section) -> str:
    return "\n".join([f"### {section.module}", "", *section.run.lines(), "",
                      *doc_blocks.markdown_table(COLUMNS, [cells(r) for r in section.rows])])


def render_block(sections: Sequence[Section]) -> str:
    return "\n\n".join([NOTE, *map(render_section, sections)]) + "\n"


def parse_block(body: str, *, page: str | Path = "page") -> list[Section]:
    """The sections `render_block` wrote (InputError for anything else)."""
    parts = body.strip("\n").split("\n\n### ")
    if parts[0] != NOTE:
        raise InputError(page, BLOCK, f"the block does not start with the generated note {NOTE!r}")
    sections = []
    for part in parts[1:]:
        heading, _, rest = part.partition("\n\n")
        run, _, table = rest.partition("\n\n")
        columns, rows = doc_blocks.parse_table(table.splitlines(), page=page)
        if tuple(columns) != COLUMNS:
            raise InputError(page, f"{BLOCK}: {heading}", f"columns {columns}, expected {list(COLUMNS)}")
        try:
            parsed = [{"name": name, "value": doc_blocks.parse_number(value), "unit": unit,
                       "target": target,
                       "ratio": doc_blocks.parse_number(ratio.removesuffix("×")) if ratio else None,
                       "baseline": baseline or None}
                      for name, value, unit, target, ratio, baseline in rows]
        except ValueError as exc:
            raise InputError(page, f"{BLOCK}: {heading}", f"not a number: {exc}") from None
        sections.append(Section(heading, doc_blocks.parse_run(run.splitlines(), page=page), parsed))
    return sections


def merge(old: Sequence[Section], new: Sequence[Section]) -> list[Section]:
    """The page's sections with this run's in their place; in MODULES order, others after."""
    by_module = {s.module: s for s in old} | {s.module: s for s in new}
    order = [short_name(m) for m in MODULES]
    return sorted(by_module.values(),
                  key=lambda s: order.index(s.module) if s.module in order else len(order))


def write_page(page: Path, sections: Sequence[Section]) -> None:
    text = doc_blocks.read_page(page, BLOCK)
    old = parse_block(doc_blocks.block(text, BLOCK, page=page), page=page)
    doc_blocks.write_block(page, BLOCK, render_block(merge(old, sections)))


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="bench/run.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("selected", nargs="*", metavar="NAME",
                        help="run only the modules whose name holds NAME (default: all)")
    parser.add_argument("--no-write", action="store_true", help="print only; leave the page as it is")
    parser.add_argument("--page", type=Path, default=PAGE, help="the page to write (default: %(default)s)")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None, *, modules: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    modules = MODULES if modules is None else modules
    console = Console(width=160)
    command = doc_blocks.command_line(["python", "bench/run.py"], argv, settings=SETTINGS,
                                      make_target=BLOCK.removeprefix("make ") if not argv else None)
    try:
        if not args.no_write:  # a page the run could not write is refused before an hour of benchmarks
            parse_block(doc_blocks.block(doc_blocks.read_page(args.page, BLOCK), BLOCK, page=args.page),
                        page=args.page)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    table = Table(title="make bench")
    for column in ("benchmark", "value", "unit", "target", "ratio", "baseline"):
        table.add_column(column, justify="right" if column in ("value", "ratio") else "left")
    sections, skipped = [], []
    for name in modules:
        if args.selected and not any(s in name for s in args.selected):
            continue
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            console.print(f"[yellow]skipped {escape(name)}: {escape(str(exc))}[/]")
            skipped.append(name)
            continue
        console.print(f"running {escape(name)} ...")
        start, at_start = doc_blocks.now(), doc_blocks.machine()
        rows = list(module.run())
        run = doc_blocks.RunInfo(doc_blocks.date_range(start, doc_blocks.now()), at_start, command)
        sections.append(Section(short_name(name), run, rows))
        for r in rows:
            ratio = f"{r['ratio']:.1f}×" if r.get("ratio") is not None else ""
            table.add_row(escape(r["name"]), f"{r['value']:.3g}", escape(r["unit"]),
                          escape(str(r.get("target") or "")), ratio, escape(r.get("baseline") or ""))
    console.print(table)
    if args.no_write:
        return 0
    if skipped or not sections:
        console.print(f"{escape(str(args.page))} not written: "
                      + (f"skipped {', '.join(skipped)}" if skipped else "no module ran"))
        return 0
    try:
        write_page(args.page, sections)
    except (InputError, OutputError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    console.print(f"wrote {len(sections)} section(s) of {escape(str(args.page))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
