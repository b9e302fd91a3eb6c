"""Benchmark `pipeline query`: one query's wall time, CLI as a fresh process, against plain DuckDB
(`python -c 'import duckdb; ...'`) on the same Parquet files, in the same run.

The output folder is a synthetic study reproduced once (cached under .bench/query/). Each
figure is the best of BENCH_QUERY_REPEAT (default 5) fresh processes, so start-up (Python,
imports) is included, as an analyst meets it. `query.module_s` is the same query through
`pipeline.report.query` without the CLI, which tells the CLI's own import cost apart.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python bench/bench_query.py`
    sys.path.insert(0, str(ROOT))

from bench.common import print_rows, row  # noqa: E402

CACHE = ROOT / ".bench" / "query"
REPEAT = int(os.environ.get("BENCH_QUERY_REPEAT", "5"))
TARGET_S = 0.5  # issue 20: within half a second of plain DuckDB
SQL = "select method, count(*) as steps from {predictions} group by method order by method"


def study_out() -> Path:
    """A reproduced synthetic study (8 participants), made once."""
    out = CACHE / "results"
    if (out / "predictions.parquet").is_file():
        return out
    from pipeline.jobs.reproduce import reproduce
    from pipeline.model.study import load_study
    from pipeline.simulate.study import simulate_study
    from pipeline.transfer.stage import TransferConfig

    study = load_study(ROOT / "sessions" / "study.toml")
    simulate_study(study, CACHE / "data", 8, seed=7)
    reproduce(study, CACHE / "data", out, config=TransferConfig(trials=10))
    return out


def best_walls(commands: dict[str, list[str]]) -> dict[str, float]:
    """Best wall time of each command over REPEAT rounds, the commands taking turns in each round
    (so that a burst of load on a shared machine hits them alike)."""
    env = {**os.environ, "CI": "1",
           "PYTHONPATH": os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH"))))}
    best = dict.fromkeys(commands, float("inf"))
    for _ in range(REPEAT):
        for name, argv in commands.items():
            start = time.perf_counter()
            done = subprocess.run(argv, env=env, capture_output=True, text=True)
            wall = time.perf_counter() - start
            if done.returncode != 0:
                raise RuntimeError(f"{name} exited {done.returncode}: {done.stderr[-2000:]}")
            best[name] = min(best[name], wall)
    return best


def run() -> list[dict[str, Any]]:
    out = study_out()
    predictions = out / "predictions.parquet"
    walls = best_walls({
        "plain": [sys.executable, "-c", "import duckdb; print(duckdb.connect().sql("
                  f"{SQL.format(predictions=f'read_parquet({str(predictions)!r})')!r}).fetchall())"],
        "cli": [sys.executable, "-m", "pipeline.cli", "query", SQL.format(predictions="predictions"),
                "--out", str(out)],
        "module": [sys.executable, "-c", "from pipeline.report import query; print(query.run_query("
                   f"{SQL.format(predictions='predictions')!r}, out={str(out)!r}).rows)"]})
    plain, cli, module = walls["plain"], walls["cli"], walls["module"]
    return [
        row("query.duckdb_s", plain, "s"),
        row("query.cli_s", cli, "s", baseline="query.duckdb_s", ratio=cli / plain),
        row("query.cli_minus_duckdb_s", cli - plain, "s", target=f"<= {TARGET_S} s"),
        row("query.module_s", module, "s", baseline="query.duckdb_s", ratio=module / plain),
        row("query.module_minus_duckdb_s", module - plain, "s", target=f"<= {TARGET_S} s"),
    ]


if __name__ == "__main__":
    print_rows(run())
