"""Shared fixtures: the study declaration, the published data, small toy tasks."""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import pytest

from pipeline.rig import Rig, load_rig
from pipeline.study import Study, load_study

ROOT = Path(__file__).resolve().parents[1]
STUDY_TOML = ROOT / "sessions" / "study.toml"

# Whether this is a CI run is decided by the environment the suite started in.
# After that, CI=1 is set for every test and subprocess: it is also what keeps
# Rerun's SDK and CLI from sending usage data.
UNDER_CI = bool(os.environ.get("CI"))
os.environ["CI"] = os.environ.get("CI") or "1"


def study_data_dir() -> Path:
    return Path(os.environ.get("STUDY_DATA", ROOT.parent / "shared" / "study-2022"))


@pytest.fixture(scope="session")
def study() -> Study:
    return load_study(STUDY_TOML)


@pytest.fixture(scope="session")
def rig(study: Study) -> Rig:
    return load_rig(study)


@pytest.fixture(scope="session")
def study_data() -> Path:
    """The published study's data; absent -> skip, except under CI where it must be there."""
    path = study_data_dir()
    if not (path / "survey_data.csv").is_file():
        reason = f"published study data not found at {path} (set STUDY_DATA)"
        if UNDER_CI:
            pytest.fail(f"{reason}; under CI it is required")
        pytest.skip(reason)
    return path


# A rendered session run end to end once per suite: the review, `pipeline correct` and the
# browser test share it (960x540 at 8 fps is the smallest rendering that segments well).
SIMULATED_ACTUAL = "0,2,2,2,2,1,3,5,6,6,6,6,4,4,4,4,7"


class SimulatedRun(NamedTuple):
    session: Path  # the session folder (manifest, videos, questionnaire, truth)
    out: Path      # the --out folder after `pipeline run`
    printed: str   # what that run printed


@pytest.fixture(scope="session")
def simulated_run(tmp_path_factory: pytest.TempPathFactory) -> SimulatedRun:
    """Simulated participant P03 rendered and run end to end (`pipeline run`). Shared: tests
    that change it work on a copy."""
    from tests.helpers import run_cli

    root = tmp_path_factory.mktemp("simulated-run")
    session, out = root / "P03", root / "out"
    run_cli("simulate", "session", "--out", session, "--participant", "3", "--seed", "5",
            "--width", "960", "--height", "540", "--fps", "8", "--actual", SIMULATED_ACTUAL)
    return SimulatedRun(session, out, run_cli("run", session, "--out", out, "--trials", "10"))


@pytest.fixture(scope="session")
def corrected_run(simulated_run: SimulatedRun, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The loop on a copy of the rendered session: segment (done by `simulated_run`) -> correct
    three steps as a reviewer would (times of the inferred step 14; swap steps 7 and 8) -> rerun."""
    import shutil

    import pandas as pd

    from tests.helpers import run_cli

    session, out, _ = simulated_run
    root = tmp_path_factory.mktemp("corrected")
    shutil.copytree(session, root / "P03")
    shutil.copytree(out, root / "out")
    session, out = root / "P03", root / "out"
    before = {name: pd.read_parquet(out / "P03" / f"{name}.parquet")
              for name in ("actual.actions", "demonstrations", "predictions")}
    printed = [
        run_cli("correct", session, "--out", out, "--task", "actual", "--step", "14",
                "--t-start", "85.9", "--t-end", "89.1"),
        run_cli("correct", session, "--out", out, "--task", "actual", "--step", "7",
                "--action", "screw propeller"),
        run_cli("correct", session, "--out", out, "--task", "actual", "--step", "8",
                "--action", "screw long bolt into tail wing"),
    ]
    rerun = run_cli("run", session, "--out", out, "--trials", "10")
    return {"session": session, "out": out, "before": before, "printed": printed, "rerun": rerun}
