"""Shared fixtures: the study declaration, the published data, small toy tasks."""

from __future__ import annotations

import fcntl
import os
import pickle
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple, TypeVar

import pytest

from pipeline.model.rig import Rig
from pipeline.model.study import Study, load_study

ROOT = Path(__file__).resolve().parents[1]
STUDY_TOML = ROOT / "sessions" / "study.toml"

# Whether this is a CI run is decided by the environment the suite started in.
# After that, CI=1 is set for every test and subprocess: it is also what keeps
# Rerun's SDK and CLI from sending usage data.
UNDER_CI = bool(os.environ.get("CI"))
os.environ["CI"] = os.environ.get("CI") or "1"

# The signal tests expect the handling an interactive shell gives: Python's KeyboardInterrupt
# for SIGINT, termination for SIGTERM and SIGHUP. A suite started in the background of a
# script (`make test &`, no job control) inherits SIGINT ignored, `nohup` SIGHUP ignored, and
# Python keeps an ignored signal ignored (so would every process a test starts): restore them.
# Only the main thread may (an xdist worker off it re-runs such tests: pytest_pyfunc_call).
RESTORED_SIGNALS = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL,
                    signal.SIGHUP: signal.SIG_DFL}
if threading.current_thread() is threading.main_thread():
    for _signal, _handler in RESTORED_SIGNALS.items():
        if signal.getsignal(_signal) is signal.SIG_IGN:
            signal.signal(_signal, _handler)


def study_data_dir() -> Path:
    return Path(os.environ.get("STUDY_DATA", ROOT.parent / "shared" / "study-2022"))


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem: pytest.Function) -> bool | None:
    """A `main_thread` test (signal handlers, Ctrl-C) where this worker runs tests off the main
    thread runs in a pytest process of its own instead: execnet sometimes starts an xdist
    worker's session on another thread (a startup race, more likely on a loaded machine:
    pytest-dev/execnet#96), where no signal handler can be set and the kernel's SIGINT goes to
    the main thread."""
    if (pyfuncitem.get_closest_marker("main_thread") is None
            or threading.current_thread() is threading.main_thread()):
        return None
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider",
                           pyfuncitem.nodeid], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          check=False)
    assert done.returncode == 0, f"{pyfuncitem.nodeid} in a process of its own:\n{done.stdout[-4000:]}"
    return True


Built = TypeVar("Built")


def built_once(factory: pytest.TempPathFactory, name: str, build: Callable[[Path], Built]) -> Built:
    """`build(folder)` once per suite run, however many xdist workers ask: a session fixture
    is per worker, and the renders behind these cost seconds each. The first worker builds
    under a lock in the run's shared temporary folder; the others wait and read its result
    (pickled beside it). A build that failed is retried by the next worker that asks."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        return build(factory.mktemp(name))
    root = factory.getbasetemp().parent / f"built-{name}"
    with open(root.with_suffix(".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        done = root.with_suffix(".pickle")
        if done.is_file():
            return pickle.loads(done.read_bytes())
        if root.exists():
            shutil.rmtree(root)  # what a failed build left
        root.mkdir()
        value = build(root)
        done.write_bytes(pickle.dumps(value))
        return value


@pytest.fixture(scope="session")
def study() -> Study:
    return load_study(STUDY_TOML)


@pytest.fixture(scope="session")
def rig(study: Study) -> Rig:
    return study.require_rig()


@pytest.fixture(scope="session")
def rendered_canonical(rig: Rig, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered canonical demonstration (1280x720, 30 fps, ~12 s), ingested for P02:
    <tmp>/canonical.mcap beside its canonical.mp4. Shared: detect tests only read it."""
    import numpy as np

    from pipeline.ingest import ingest_recording
    from pipeline.simulate.render import RenderSettings, render_recording

    def build(out: Path) -> Path:
        video = out / "canonical.mp4"
        render_recording(rig, "canonical", [0], out_video=video, rng=np.random.default_rng(5),
                         settings=RenderSettings(width=1280, height=720, fps=30.0))
        ingest_recording(video, out / "canonical.mcap", participant="P02", task="canonical")
        return out / "canonical.mcap"

    return built_once(tmp_path_factory, "rendered", build)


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


# Output folders for the analyst tools (figures, notebooks, query): built once, shared.


@pytest.fixture(scope="session")
def synthetic_results(study: Study, tmp_path_factory: pytest.TempPathFactory):
    from tests.report_fixtures import synthetic_study_results

    return built_once(tmp_path_factory, "synthetic-study", lambda root: synthetic_study_results(study, root))


@pytest.fixture(scope="session")
def published_results(study: Study, study_data: Path, tmp_path_factory: pytest.TempPathFactory):
    from tests.report_fixtures import published_results

    return built_once(tmp_path_factory, "published-study",
                      lambda root: published_results(study, study_data, root))


@pytest.fixture(scope="session")
def session_run(tmp_path_factory: pytest.TempPathFactory):
    from tests.report_fixtures import rendered_session_run

    return built_once(tmp_path_factory, "session-run", rendered_session_run)


@pytest.fixture(scope="session")
def tagged_clip(rig: Rig, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 90-frame overhead clip (mp4) with the rig's corner tags and canonical-task tags that
    detect and segment accept; shared: copy it before changing it."""
    from tests.builders import _canonical_layout, compose_clip

    return built_once(tmp_path_factory, "tagged", lambda root: compose_clip(
        root / "canonical.mcap", rig, _canonical_layout, 90).with_suffix(".mp4"))


@pytest.fixture(scope="session")
def simulated_session(study: Study, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered simulated session (P03, 640x360 at 10 frames/s: 44 s canonical, 111 s actual),
    with questionnaire and truth; shared: copy what you change."""
    from pipeline.model.session import Simulated
    from pipeline.simulate import simulate_session

    def build(root: Path) -> Path:
        simulate_session(study, root / "P03", 3,
                         simulated=Simulated(seed=5, width=640, height=360, fps=10.0))
        return root / "P03"

    return built_once(tmp_path_factory, "simulated", build)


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

    def build(root: Path) -> SimulatedRun:
        session, out = root / "P03", root / "out"
        run_cli("simulate", "session", "--out", session, "--participant", "3", "--seed", "5",
                "--width", "960", "--height", "540", "--fps", "8", "--actual", SIMULATED_ACTUAL)
        return SimulatedRun(session, out, run_cli("run", session, "--out", out, "--trials", "10"))

    return built_once(tmp_path_factory, "simulated-run", build)


@pytest.fixture(scope="session")
def corrected_run(simulated_run: SimulatedRun, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The loop on a copy of the rendered session: segment (done by `simulated_run`) -> correct
    three steps as a reviewer would (times of step 14; swap steps 7 and 8) -> rerun."""
    import pandas as pd

    from tests.helpers import run_cli

    def build(root: Path) -> dict:
        shutil.copytree(simulated_run.session, root / "P03")
        shutil.copytree(simulated_run.out, root / "out")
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

    return built_once(tmp_path_factory, "corrected", build)
