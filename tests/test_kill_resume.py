"""Kill and resume: `kill -9` of `pipeline run` and `study run` at points
chosen by frame and record counts (pipeline/io/faults.py), then the same command again: the
outputs equal a clean run's (Parquet contents and provenance, MCAP messages and metadata,
review data), no temporary file is left, no process of the killed run is alive.

`make test` tries the DEFAULT points; `make faults` (PIPELINE_FAULTS=all) the whole MATRIX.
"""

from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path

import pandas as pd
import pytest

from pipeline.simulate.study import simulate_study
from tests.builders import annotated_sessions, demonstration_csv
from tests.kill_resume import (
    Point,
    assert_same_outputs,
    census,
    kill_count,
    kill_env,
    leftovers,
    run,
    snapshot,
    start,
    survivors,
)

# Guarantees that other branches deliver; while one is listed here, a test that fails only for
# its reason is marked xfail with it. Remove the entry when the branch is merged.
AWAITING = {
}

MATRIX = [
    # pipeline run: ingest (frames written), detect (frames decoded, in the workers), the MCAP
    # rewrites of detect and segment (messages copied), and every atomic commit of every stage
    *(Point("run", "ingest.frame", f) for f in (0.0, 0.5, 1.0)),
    *(Point("run", "detect.frame", f) for f in (0.0, 0.5, 1.0)),
    *(Point("run", "mcap.message", f) for f in (0.25, 0.75)),
    *(Point("run", "commit", label) for label in (
        "canonical.mcap#1", "canonical.detect.json", "canonical.mcap#2", "canonical.detections.parquet",
        "canonical.mcap#3", "canonical.quality.json", "canonical.actions.parquet", "features.parquet",
        "participants.parquet", "ratings.parquet",
        "explanations.parquet", "demonstrations.parquet", "weights.parquet", "predictions.parquet",
        "summary.parquet", "tests.parquet", "review.rrd")),
    # study run: inside a session, then the study folder (its tables, study.rrd, the swap)
    Point("study", "ingest.frame", 0.5),
    Point("study", "detect.frame", 0.5),
    Point("study", "mcap.message", 0.5),
    Point("study", "commit", "review.rrd#1"),
    Point("study", "commit", "tests.parquet#2"),
    Point("study", "commit", "weights.parquet#3"),
    Point("study", "commit", "tests.parquet#3"),
    Point("study", "commit", "study.rrd"),
    Point("study", "commit", "study"),
]
# `study run` killed outright and resumed is also in tests/test_study_dask.py; its points here (a
# Dask cluster each, ~30 s) run in `make faults`.
DEFAULT = [Point("run", "detect.frame", 0.5), Point("run", "commit", "canonical.actions.parquet")]
SELECTED = MATRIX if os.environ.get("PIPELINE_FAULTS") == "all" else DEFAULT


@pytest.fixture(scope="module")
def sessions(study, simulated_session, tmp_path_factory) -> Path:
    """P03: the canonical task on video (the first 20 s of the simulated one: 200 frames at
    640x360), the actual task annotated; P01: both tasks annotated. Both with questionnaires."""
    root = tmp_path_factory.mktemp("killresume") / "sessions"
    video = root / "P03"
    video.mkdir(parents=True)
    for name in ("canonical.mp4", "questionnaire.csv"):
        shutil.copy(simulated_session / name, video / name)
    truth = pd.read_csv(simulated_session / "truth.csv")
    (video / "actual.csv").write_text(
        demonstration_csv(study, "actual", truth.query("task == 'actual'").action_id))
    (video / "session.toml").write_text(
        'participant = "P03"\nquestionnaire = "questionnaire.csv"\n'
        '[recordings.canonical]\nvideo = "canonical.mp4"\nclip = [0, 20]\n'
        '[recordings.actual]\ndemonstration = "actual.csv"\n')
    annotated_sessions(study, root.parent, 1, seed=2)  # P01, in root
    return root


@pytest.fixture(scope="module")
def clean_runs(sessions):
    """Per command, once: (argv, OUT, the clean run's outputs, its checkpoint census)."""
    cache: dict[str, tuple[list[str], Path, dict, list]] = {}

    def get(command: str) -> tuple[list[str], Path, dict, list]:
        if command not in cache:
            out = sessions.parent / f"out-{command}"
            target = ["run", str(sessions / "P03")] if command == "run" else ["study", "run", str(sessions)]
            argv = [*target, "--out", str(out), "--trials", "5"]
            trace = sessions.parent / f"census-{command}.txt"
            code, log = run(argv, sessions.parent / f"clean-{command}.log", PIPELINE_FAULT_TRACE=str(trace))
            assert code == 0, log
            cache[command] = (argv, out, snapshot(out), census(trace))
        return cache[command]
    return get


@pytest.mark.parametrize("point", SELECTED, ids=lambda p: p.id)
def test_kill_and_resume(point, clean_runs, tmp_path):
    argv, out, clean, events = clean_runs(point.command)
    shutil.rmtree(out)  # the same OUT as the clean run: provenance names its paths
    n = kill_count(events, point)
    process = start(argv, tmp_path / "killed.log", **kill_env(events, point, tmp_path / "kill-counter"))
    assert process.wait(timeout=900) == -signal.SIGKILL, (tmp_path / "killed.log").read_text()[-2000:]
    alive = survivors(process)
    code, log = run(argv, tmp_path / "rerun.log")
    assert code == 0, log
    assert_same_outputs(snapshot(out), clean)
    problems = {"survivors": alive, "temporaries": leftovers(out)}
    for reason, found in problems.items():
        if found and reason in AWAITING:
            pytest.xfail(f"{reason} {found}: awaiting {AWAITING[reason]}")
        assert not found, f"{reason} after kill at {point.point}={n}: {found}"


def test_killed_between_retiring_the_old_folder_and_renaming_the_new_one_in(study, tmp_path):
    """`study reproduce` over its own earlier output, killed at the one moment the output
    folder is not there (the old one renamed aside, the new one not yet in): the old results
    wait beside it under a hidden name, and the next run puts them back before replacing them."""
    data = tmp_path / "data"
    simulate_study(study, data, 3, seed=4)
    out = tmp_path / "results"
    argv = ["study", "reproduce", "--data", str(data), "--out", str(out), "--trials", "5"]
    code, log = run(argv, tmp_path / "clean.log")
    assert code == 0, log
    clean = snapshot(out)
    process = start(argv, tmp_path / "killed.log", PIPELINE_KILL_AT="swap=1")
    assert process.wait(timeout=300) == -signal.SIGKILL, (tmp_path / "killed.log").read_text()[-2000:]
    assert not out.exists()
    [retired] = [p for p in tmp_path.iterdir() if p.name.startswith(".results.old-")]
    assert_same_outputs(snapshot(retired), clean)  # nothing lost: the old results, whole
    code, log = run(argv, tmp_path / "rerun.log")
    assert code == 0, log
    assert_same_outputs(snapshot(out), clean)
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
