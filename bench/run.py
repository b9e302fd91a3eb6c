"""`make bench`: every benchmark module's rows, with ratios to baselines measured in the same run.

Machines here are shared and noisy: read the ratios, not only the absolute figures.
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("CI", "1")  # keeps Rerun (review bench) from sending usage data

MODULES = ["bench.bench_transfer", "bench.bench_render", "bench.bench_ingest", "bench.bench_detect",
           "bench.bench_review", "bench.bench_study", "bench.bench_cli"]


def main(selected: list[str]) -> int:
    console = Console(width=160)
    table = Table(title="make bench")
    for column in ("benchmark", "value", "unit", "target", "ratio", "baseline"):
        table.add_column(column, justify="right" if column in ("value", "ratio") else "left")
    for name in MODULES:
        if selected and not any(s in name for s in selected):
            continue
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            console.print(f"[yellow]skipped {name}: {exc}[/]")
            continue
        console.print(f"running {name} ...")
        for r in module.run():
            ratio = f"{r['ratio']:.1f}×" if r.get("ratio") is not None else ""
            table.add_row(r["name"], f"{r['value']:.3g}", r["unit"], str(r.get("target") or ""),
                          ratio, r.get("baseline") or "")
    console.print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
