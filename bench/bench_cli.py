"""`pipeline --help` and `pipeline COMMAND --help` against `python -c pass`: a help that imports
only the light parser module (issue 18's target: within 0.3 s of the bare interpreter)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

from bench.common import best_time, row

PIPELINE = Path(sys.executable).parent / "pipeline"


def _command(argv: list[str]) -> None:
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL)


def run() -> list[dict[str, Any]]:
    bare = best_time(lambda: _command([sys.executable, "-c", "pass"]), repeat=7)
    rows = [row("python -c pass", bare, "s")]
    for words in (["--help"], ["run", "--help"], ["study", "reproduce", "--help"]):
        seconds = best_time(lambda w=words: _command([str(PIPELINE), *w]), repeat=7)
        rows.append(row(f"pipeline {' '.join(words)}", seconds, "s", baseline="python -c pass",
                        ratio=seconds / bare, target=f"≤ +0.3 s (+{seconds - bare:.2f} s)"))
    return rows
