"""Output folders the analyst tools (figures, notebooks, query) are tested on.

Built once per session by the fixtures in conftest.py; each is what a pipeline command
leaves behind, made as small as still means something.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from pipeline.cli import main
from pipeline.jobs.reproduce import ReproduceResult, reproduce
from pipeline.model.study import Study
from pipeline.simulate.study import simulate_study
from pipeline.transfer.stage import TransferConfig

# A rendered session small enough for the suite: tags still decode at 640x360 and the
# segmenter still finds steps at 10 fps (tests/test_accuracy.py checks accuracy properly).
SMALL_SESSION = ["--participant", "3", "--seed", "5", "--width", "640", "--height", "360",
                 "--fps", "10"]


@dataclass(frozen=True)
class StudyResults:
    """`study reproduce` output: OUT/<table>.parquet and OUT/figures/."""

    data: Path
    out: Path
    result: ReproduceResult

    def tables(self) -> dict[str, pd.DataFrame]:
        return {name: pd.read_parquet(path) for name, path in self.result.files.items()}


@dataclass(frozen=True)
class SessionRun:
    """`pipeline run` of one rendered session: OUT/<P>/..., and what it printed."""

    session: Path
    out: Path
    participant: str
    printed: str


def synthetic_study_results(study: Study, root: Path, *, participants: int = 6,
                            seed: int = 7) -> StudyResults:
    """`make example-study` in small: a synthetic study reproduced, with its true weights. Its
    people are the `optimal` population's (the API default), not the fitted one `make
    example-study` now simulates: with the fitted population's sparse Dirichlet weights all 6
    answer some factor question alike, and the answer-figure tests' Spearman rho is undefined."""
    simulate_study(study, root / "data", participants, seed=seed)
    result = reproduce(study, root / "data", root / "results", config=TransferConfig(trials=10))
    return StudyResults(root / "data", root / "results", result)


def published_results(study: Study, data: Path, root: Path) -> StudyResults:
    result = reproduce(study, data, root / "results", config=TransferConfig())
    return StudyResults(data, root / "results", result)


def rendered_session_run(root: Path) -> SessionRun:
    """`pipeline simulate session` + `pipeline run` (CLI, in-process), printed output kept."""
    session, out = root / "sessions" / "P03", root / "out"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["simulate", "session", "--out", str(session), *SMALL_SESSION]) == 0
        assert main(["run", str(session), "--out", str(out)]) == 0
    return SessionRun(session, out, "P03", printed.getvalue())
