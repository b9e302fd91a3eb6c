"""The figures' share of `study reproduce`'s wall time (issue 20: at most a third), and what a
second reproduce into the same folder costs when the tables, hence the figures, are unchanged."""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pandas as pd

from bench.bench_transfer import study_data
from bench.common import best_time, print_rows, row
from pipeline.io.processes import machine_workers
from pipeline.model.study import load_study
from pipeline.report.figures import write_figures
from pipeline.simulate.study import simulate_study

TABLES = ("predictions", "weights", "summary", "tests", "participants")  # all five figures


def run() -> list[dict[str, Any]]:
    with tempfile.TemporaryDirectory() as tmp:
        data_dir, label = study_data(), "published 19 participants"
        if data_dir is None:
            data_dir, label = Path(tmp) / "data", "synthetic 19 participants"
            simulate_study(load_study(None), data_dir, 19, seed=0)
        out = Path(tmp) / "out"
        cli = [sys.executable, "-m", "pipeline.cli", "study", "reproduce", "--data", str(data_dir)]
        fresh, again, report = [], [], []
        for i in range(3):  # interleaved, so all three see the same load
            t0 = time.perf_counter()
            subprocess.run([*cli, "--figures", "paper", "--out", str(out / str(i))], check=True,
                           capture_output=True)
            fresh.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            subprocess.run([*cli, "--figures", "paper", "--out", str(out / str(i))], check=True,
                           capture_output=True)
            again.append(time.perf_counter() - t0)
            t0 = time.perf_counter()  # the default style, `report`
            subprocess.run([*cli, "--out", str(out / f"report{i}")], check=True, capture_output=True)
            report.append(time.perf_counter() - t0)
        wall, wall_again, wall_report = min(fresh), min(again), min(report)
        tables = {name: pd.read_parquet(out / "0" / f"{name}.parquet") for name in TABLES}
        workers = machine_workers()  # as `study reproduce` draws them
        questionnaire = load_study(None).questionnaire  # the answers' figures' comparisons
        draw: dict[str, float] = {}
        for style in ("paper", "report"):
            target = Path(tmp) / style
            draw[style] = best_time(lambda target=target, style=style: write_figures(
                tables, target, style=style, workers=workers, questionnaire=questionnaire), repeat=3)
        # the three figures of the methods alone (what was drawn before the answers' two)
        draw["three"] = best_time(lambda: write_figures(
            {n: t for n, t in tables.items() if n != "participants"}, Path(tmp) / "three",
            style="paper", workers=workers), repeat=3)

    name = f"study reproduce --figures paper, {label}"
    name_report = f"study reproduce (figures: report, the default), {label}"
    return [
        row(name, wall, "s wall"),
        row("figures drawn (all five), paper style (PDF + SVG + 300 dpi PNG)", draw["paper"], "s wall",
            name, draw["paper"] / wall, "<= 0.33 of reproduce"),
        row(name_report, wall_report, "s wall"),
        row("figures drawn (all five), report style (PNG + SVG)", draw["report"], "s wall",
            name_report, draw["report"] / wall_report, "<= 0.33 of reproduce"),
        row("figures drawn, paper style, the three of the methods only", draw["three"], "s wall",
            name, draw["three"] / wall, "printed"),
        row(f"{name}, again into the same folder (figures unchanged: copied)", wall_again, "s wall",
            name, wall_again / wall, "printed"),
    ]


if __name__ == "__main__":
    print_rows(run())
