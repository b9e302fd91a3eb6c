"""`pipeline study run` on Dask: a LocalCluster and a separately started scheduler and worker.

Five session folders: three good ones (P01 with a small rendered canonical video, P02 and P03
with hand-annotated demonstrations only), P04 whose actual video is corrupt (its canonical one
is fine) and P05 whose manifest is bad. The run must record both failures, finish the other
three, give the tables a sequential `pipeline run` gives, the same whatever the scheduler or
the worker count, bind nothing but 127.0.0.1, pick up where an interrupted run stopped and
leave no process behind.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import pandas as pd
import psutil
import pytest

from pipeline.cli import main
from pipeline.detect import ChunkSpec, plan_chunks
from pipeline.jobs import cluster as cluster_jobs
from pipeline.jobs.plan import SessionPlan, plan_tasks
from pipeline.jobs.reproduce import write_tables
from pipeline.jobs.study_tables import collect_study_tables
from pipeline.model.session import Simulated, load_session
from pipeline.simulate.study import simulate_study
from pipeline.transfer import TransferConfig
from tests.builders import demonstration_csv
from tests.video_fixtures import garbage

ROOT = Path(__file__).resolve().parents[1]
GOOD = ("P01", "P02", "P03")
TABLES = ("participants", "ratings", "explanations", "demonstrations", "weights", "predictions", "summary",
          "tests")
LOOPBACK = ("127.0.0.1", "::1")




def _manifest(participant: str, canonical: str, actual: str) -> str:
    def rec(task: str, kind: str) -> str:
        return f'[recordings.{task}]\n{kind} = "{task}.{"mp4" if kind == "video" else "csv"}"\n'
    return (f'participant = "{participant}"\nquestionnaire = "../../data/survey_data.csv"\n'
            + rec("canonical", canonical) + rec("actual", actual))


@pytest.fixture(scope="module")
def sessions(study, simulated_session, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dask-study")
    people = simulate_study(study, root / "data", 5, seed=3)
    video = simulated_session / "canonical.mp4"  # shared: 640x360 at 10 fps, 44 s, ~440 frames
    kinds = {"P01": ("video", "demonstration"), "P02": ("demonstration", "demonstration"),
             "P03": ("demonstration", "demonstration"), "P04": ("video", "video")}
    for person in people[:4]:
        folder = root / "sessions" / person.participant
        folder.mkdir(parents=True)
        canonical, actual = kinds[person.participant]
        for task, kind in (("canonical", canonical), ("actual", actual)):
            if kind == "demonstration":
                (folder / f"{task}.csv").write_text(demonstration_csv(study, task, person.sequences[task]))
        if canonical == "video":
            shutil.copy(video, folder / "canonical.mp4")
        if actual == "video":
            garbage(folder / "actual.mp4")  # P04: a corrupt video
        (folder / "session.toml").write_text(_manifest(person.participant, canonical, actual))
    bad = root / "sessions" / "P05"
    bad.mkdir()
    (bad / "session.toml").write_text('participant = "P05"\n[recordings.assembly]\n'
                                      'demonstration = "a.csv"\n')
    return root


def _tree() -> list[psutil.Process]:
    me = psutil.Process()
    return [me, *me.children(recursive=True)]


@contextlib.contextmanager
def listening_sockets() -> Iterator[set[tuple[str, str, int]]]:
    """Every listening socket this process and its descendants open meanwhile: (name, ip, port)."""
    seen: set[tuple[str, str, int]] = set()
    stop = threading.Event()

    def poll() -> None:
        while not stop.is_set():
            pids = {}
            for p in _tree():
                with contextlib.suppress(psutil.Error):
                    pids[p.pid] = " ".join(p.cmdline()[:3])
            for c in psutil.net_connections(kind="inet"):
                if c.status == psutil.CONN_LISTEN and c.pid in pids:
                    seen.add((pids[c.pid], c.laddr.ip, c.laddr.port))
            stop.wait(0.3)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        yield seen
    finally:
        stop.set()
        thread.join()


def _study_run(sessions: Path, out: Path, *extra: str) -> tuple[int, str]:
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(["study", "run", str(sessions / "sessions"), "--out", str(out), "--trials", "10",
                     *extra])
    return code, printed.getvalue()


@pytest.fixture(scope="module")
def local_run(sessions):
    out = sessions / "out-local"
    with listening_sockets() as sockets:
        code, printed = _study_run(sessions, out, "--workers", "2")
    return out, code, printed, sockets


def _status(out: Path) -> pd.DataFrame:
    return pd.read_parquet(out / "study" / "status.parquet")


def _row(status: pd.DataFrame, participant: str, stage: str, recording: str | None = None) -> pd.Series:
    rows = status[(status.participant == participant) & (status.stage == stage)
                  & ((status.recording == recording) if recording else status.recording.isna())]
    assert len(rows) == 1, (participant, stage, recording, rows)
    return rows.iloc[0]


def _outputs(out: Path) -> dict[str, pd.DataFrame]:
    """Every table a run makes: per participant, per recording, and the study's."""
    found = {}
    for person in GOOD:
        for path in sorted((out / person).glob("*.parquet")):
            found[f"{person}/{path.name}"] = pd.read_parquet(path)
    for name in TABLES:
        found[f"study/{name}"] = pd.read_parquet(out / "study" / f"{name}.parquet")
    return found


def _assert_same_tables(ours: dict[str, pd.DataFrame], theirs: dict[str, pd.DataFrame]) -> None:
    assert sorted(ours) == sorted(theirs)
    for name in ours:
        pd.testing.assert_frame_equal(ours[name], theirs[name], obj=name)


def test_the_graph_has_the_real_dependencies(study, sessions):
    plans = [SessionPlan(p.name, p, load_session(p, study)) for p in
             sorted((sessions / "sessions").glob("P0[1-4]"))]
    specs, known = plan_tasks(plans)
    needs = {s.key: s.needs for s in specs}
    assert needs["detect/P01/canonical"] == ("ingest/P01/canonical",)
    assert needs["segment/P01/canonical"] == ("detect/P01/canonical",)
    assert needs["transfer/P01"] == ("segment/P01/canonical",)  # the actual task is a CSV: no video tasks
    assert needs["transfer/P02"] == () and "ingest/P02/canonical" not in needs
    assert needs["transfer/P04"] == ("segment/P04/canonical", "segment/P04/actual")
    assert needs["review/P04"] == ("transfer/P04",)
    assert needs["study"] == ("transfer/P01", "transfer/P02", "transfer/P03", "transfer/P04")
    assert known == []
    assert len(specs) == 3 + 6 + 4 * 2 + 1  # recordings' stages, transfer + review, study


def test_failures_are_isolated_and_the_rest_equals_a_sequential_run(study, sessions, local_run, tmp_path):
    out, code, printed, sockets = local_run
    assert code == 1, printed
    assert "2 worker(s)" in printed
    status = _status(out)
    # P04: its actual video is corrupt; its canonical recording is still processed.
    failed = _row(status, "P04", "ingest", "actual")
    assert failed.state == "failed" and failed.error.startswith("error: ")
    assert "P04/actual.mp4" in failed.error
    assert "\n" not in failed.error and failed.worker.startswith("tcp://127.0.0.1:")
    assert pd.isna(failed.detail)  # bad input: the one line says it all, no traceback
    for stage in ("detect", "segment"):
        assert _row(status, "P04", stage, "actual").error == "ingest P04 actual failed"
    assert _row(status, "P04", "segment", "canonical").state == "done"
    assert {_row(status, "P04", s).state for s in ("transfer", "review")} == {"not run"}
    # P05: a bad manifest fails its session only, at load.
    load = status[status.session == "P05"]
    assert load.stage.tolist() == ["load"] and load.state.tolist() == ["failed"]
    assert "recordings.assembly: unknown task 'assembly'" in load.error.iloc[0]
    # Everything else finished, with where and when.
    good = status[status.participant.isin(GOOD)]
    assert set(good.state) == {"done"} and good.duration_s.gt(0).all()
    assert (good.end >= good.start).all() and good.worker.str.startswith("tcp://127.0.0.1:").all()
    # its chunks ran as Dask tasks of their own (the plan's count), not in a pool inside a worker
    plan = plan_chunks(out / "P01" / "canonical.mcap", chunk_s=study.detector.chunk_s)
    assert len(plan) >= 4
    detail = _row(status, "P01", "detect", "canonical").detail
    assert "homography segment(s)" in detail and f"; {len(plan)} chunk task(s) on " in detail, detail
    study_row = status[status.stage == "study"].iloc[0]
    assert study_row.state == "done" and study_row.detail == "3 of 4 sessions with a questionnaire"
    assert set(pd.read_parquet(out / "study" / "weights.parquet").participant) == set(GOOD)
    assert "study tables over 3 of 5 sessions; left out: P04 (ingest actual failed: error: " in printed
    assert "P05 (load failed: error: " in printed and "t(2)" in printed
    # A sequential run of the three good sessions gives the same tables.
    sequential = tmp_path / "sequential"
    for person in GOOD:
        assert main(["run", str(sessions / "sessions" / person), "--out", str(sequential),
                     "--workers", "1", "--trials", "10"]) == 0
    write_tables(sequential / "study", collect_study_tables(sequential, list(GOOD), TransferConfig().methods),
                 {})
    _assert_same_tables(_outputs(out), _outputs(sequential))
    # Nothing listened anywhere but on loopback (scheduler, nannies, workers, HTTP endpoints).
    assert len(sockets) >= 5, sockets
    assert {ip for _, ip, _ in sockets} <= set(LOOPBACK), sockets


def test_study_status_prints_the_table(local_run, capsys):
    out = local_run[0]
    assert main(["study", "status", str(out)]) == 1
    printed = capsys.readouterr().out
    lines = [line for line in printed.splitlines() if line.startswith("P04\t")]  # tab-separated
    assert any("actual" in line and "ingest" in line and "failed" in line for line in lines), printed
    assert any("transfer" in line and "not run" in line for line in lines)
    summary = printed.splitlines()[-1]
    assert "19 tasks: 13 done, 2 failed, 4 not run. study tables over 3 of 5 sessions" in summary, summary


def test_bad_arguments_give_one_line_and_exit_2(sessions, tmp_path, capsys, monkeypatch):
    assert main(["study", "status", str(tmp_path)]) == 2
    assert "status.parquet: missing: run `pipeline study run" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["study", "run", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no session folders" in capsys.readouterr().err
    assert _study_run(sessions, tmp_path / "o", "--workers", "0")[0] == 2
    assert "--workers: expected an integer 1-64, got '0'" in capsys.readouterr().err
    monkeypatch.setattr(cluster_jobs, "CONNECT_TIMEOUT_S", 2)
    assert _study_run(sessions, tmp_path / "o", "--scheduler", "tcp://127.0.0.1:9")[0] == 2
    assert "--scheduler: cannot connect to tcp://127.0.0.1:9" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, (str(ROOT),
                                                                      os.environ.get("PYTHONPATH"))))}


def _wait_for(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.2)


def _descendants(*processes: subprocess.Popen) -> list[psutil.Process]:
    found = []
    for process in processes:
        with contextlib.suppress(psutil.NoSuchProcess):
            parent = psutil.Process(process.pid)
            found += [parent, *parent.children(recursive=True)]
    return found


def _gone(processes: list[psutil.Process]) -> bool:
    return not [p for p in processes if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]


def test_a_separate_scheduler_and_worker_give_the_same_tables(sessions, local_run, tmp_path):
    dask = str(Path(sys.executable).parent / "dask")
    info = tmp_path / "scheduler.json"
    with listening_sockets() as sockets:
        scheduler = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                                      "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(info)],
                                     env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        worker = None
        try:
            _wait_for(info.is_file, 60, "the scheduler file")
            address = json.loads(info.read_text())["address"]
            worker = subprocess.Popen([dask, "worker", address, "--host", "127.0.0.1", "--nworkers", "1",
                                       "--nthreads", "1", "--dashboard-address", "127.0.0.1:0"],
                                      env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            out = tmp_path / "out"
            code, printed = _study_run(sessions, out, "--scheduler", address, "--workers", "1")
            assert code == 1 and f"scheduler {address}: 1 worker(s)" in printed
            _assert_same_tables(_outputs(out), _outputs(local_run[0]))
            assert _status(out).worker.dropna().nunique() == 1
            # Again: every stage output is up to date (the review and the study tables are redone).
            code, _ = _study_run(sessions, out, "--scheduler", address)
            status = _status(out)
            good = status[status.participant.isin(GOOD)]
            assert set(good[good.stage != "review"].state) == {"up to date"}
            _assert_same_tables(_outputs(out), _outputs(local_run[0]))
            processes = _descendants(scheduler, worker)
            assert len(processes) >= 3  # scheduler, nanny, worker
        finally:
            for process in (worker, scheduler):
                if process is not None:
                    process.terminate()
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        process.wait(timeout=30)
                    if process.poll() is None:
                        process.kill()
    _wait_for(lambda: _gone(processes), 30, "the scheduler, nanny and worker to exit")
    assert {ip for _, ip, _ in sockets} <= set(LOOPBACK), sockets
    assert any("scheduler" in name for name, _, _ in sockets)


def _interrupt(command: list[str], when, how: str) -> tuple[int, list[psutil.Process]]:
    """Start `command` in its own process group, and once `when()` interrupt it: "kill" sends
    SIGKILL to the study run's process only (no clean-up runs), "ctrl-c" SIGINT to the group."""
    run = subprocess.Popen(command, env={**_env(), "PYTHONUNBUFFERED": "1"}, cwd=ROOT,
                           start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    printed: list[str] = []
    reader = threading.Thread(target=lambda: printed.extend(run.stdout or ()), daemon=True)
    reader.start()
    try:
        _wait_for(lambda: when(printed) or run.poll() is not None, 240, "the moment to interrupt")
        assert run.poll() is None, "".join(printed)
        processes = _descendants(run)
        if how == "kill":
            run.kill()
        else:
            os.killpg(run.pid, signal.SIGINT)
        run.wait(timeout=60)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
    return run.returncode, processes


def test_an_interrupted_run_picks_up_where_it_stopped(sessions, local_run, tmp_path):
    out = tmp_path / "out"
    command = [sys.executable, "-m", "pipeline.cli", "study", "run", str(sessions / "sessions"), "--out",
               str(out), "--trials", "10", "--workers", "1"]
    # killed outright once a first recording is detected: its worker exits by itself
    code, processes = _interrupt(command, lambda _: any(out.glob("*/canonical.detections.parquet")), "kill")
    assert code == -signal.SIGKILL and len(processes) >= 2  # the run and its worker
    _wait_for(lambda: _gone(processes), 30, "the cluster's processes to exit")
    # the one waited for, and any other that finished between that look and the kill (these
    # recordings' detects take a fraction of a second; the look and the kill, under load, more)
    detected = sorted(path.parent.name for path in out.glob("*/canonical.detections.parquet"))
    assert detected
    assert not (out / "study").exists()  # the study folder comes last: nothing half-written
    assert len(list((out / ".scratch").iterdir())) == 1  # the killed run's Dask scratch, in --out
    # Ctrl-C as soon as the next run has its cluster: it stops, cancels and closes it
    code, processes = _interrupt(command, lambda printed: any("local cluster" in line for line in printed),
                                 "ctrl-c")
    assert code != 0
    _wait_for(lambda: _gone(processes), 30, "the cluster's processes to exit")
    assert not (out / "study").exists()
    assert not (out / ".scratch").exists()  # the killed run's swept, its own removed
    code, _ = _study_run(sessions, out, "--workers", "1")
    assert code == 1
    status = _status(out)
    assert [_row(status, person, "detect", "canonical").state for person in detected] == \
        ["up to date"] * len(detected)
    _assert_same_tables(_outputs(out), _outputs(local_run[0]))


def test_a_task_records_what_became_of_it(study, sessions, tmp_path):
    """`run_task` as a worker runs it, in this process: render, a failed upstream, a crash."""
    from pipeline.jobs import Options, Outcome
    from pipeline.jobs.plan import StudyTask
    from pipeline.jobs.study import _collect
    from pipeline.jobs.tasks import run_task
    from pipeline.simulate.session import manifest_text

    folder = tmp_path / "sim"
    folder.mkdir()
    (folder / "session.toml").write_text(manifest_text("P07", ("canonical", "actual"), Simulated(
        seed=1, user_id=7, width=320, height=240, fps=2.0)))
    session = load_session(folder, study, check_files=False)
    options = Options(tmp_path / "out", transfer=TransferConfig(trials=2))
    render = run_task(StudyTask("render/sim", "render", "sim", session), study, options)
    assert render.state == "done" and render.detail.startswith("rendered 3 missing file(s)")
    assert (folder / "actual.mp4").is_file() and not load_session(folder, study).missing_files()
    assert render.worker is None and render.duration_s > 0  # not on a Dask worker
    failed = Outcome("sim", "P07", "actual", "ingest", "failed", "error: x")
    spec = StudyTask("detect/sim/actual", "detect", "sim", session, "actual", ("ingest/sim/actual",))
    blocked = run_task(spec, study, options, failed)
    assert (blocked.state, blocked.error, blocked.start) == ("not run", "ingest P07 actual failed", None)
    segment = StudyTask("segment/sim/actual", "segment", "sim", session, "actual", (spec.key,))
    assert run_task(segment, study, options, blocked).error == "ingest P07 actual failed"
    # a bug raises out of the task; Dask hands the client its exception and traceback
    crash_spec = StudyTask("review/sim", "review", "sim", None)
    with pytest.raises(AssertionError) as raised:
        run_task(crash_spec, study, options)
    future = SimpleNamespace(status="error", exception=lambda: raised.value,
                             traceback=lambda: raised.value.__traceback__)
    crash = _collect(future, crash_spec, {})
    assert crash.state == "failed" and crash.error == "AssertionError: "
    # a bug's traceback is kept for whoever debugs it (bad input's one line is enough)
    assert crash.detail.startswith("Traceback") and "tasks.py\", line" in crash.detail
    assert crash.detail.rstrip().endswith("AssertionError")


def test_a_sessions_bug_fails_its_tasks_and_the_study_still_joins_the_others(monkeypatch):
    """On a real (in-process) Dask cluster: session b's transfer raises a bug. Its record is
    failed with the traceback, its review is not run, session a goes on, and the study task
    runs with both transfers' records (it joins those that succeeded)."""
    from distributed import Client, LocalCluster

    from pipeline.io.processes import SignalFlag
    from pipeline.jobs import Options, Outcome
    from pipeline.jobs import tasks as tasks_module
    from pipeline.jobs.plan import StudyTask
    from pipeline.jobs.study import StudyProgress, _execute

    given = {}

    def transfer(task, study, options, upstream):
        if task.folder == "b":
            raise ZeroDivisionError("a bug of ours")
        return Outcome(task.folder, "P01", None, "transfer", "done"), None

    def review(task, study, options, upstream):
        return Outcome(task.folder, "P01", None, "review", "done"), None

    def study_stage(task, study, options, upstream):
        given["study"] = [(o.folder, o.state) for o in upstream]
        return Outcome(None, None, None, "study", "done"), None

    monkeypatch.setattr(tasks_module, "_TASKS", {"transfer": transfer, "review": review,
                                                 "study": study_stage})
    specs = [StudyTask("transfer/a", "transfer", "a", None), StudyTask("transfer/b", "transfer", "b", None),
             StudyTask("review/a", "review", "a", None, None, ("transfer/a",)),
             StudyTask("review/b", "review", "b", None, None, ("transfer/b",)),
             StudyTask("study", "study", None, None, None, ("transfer/a", "transfer/b"), -1)]
    # in this process (its threads; inproc transport, no socket), so the patched stages run
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        records = _execute(client, specs, None, Options(Path("out")), StudyProgress(total=5), None,
                           SignalFlag())
    assert records["transfer/b"].state == "failed"
    assert records["transfer/b"].error == "ZeroDivisionError: a bug of ours"
    bug = records["transfer/b"].detail
    assert bug.startswith("Traceback") and "in transfer" in bug and bug.endswith("a bug of ours")
    # when, where and for how long it ran, as for a task that did not raise
    failed, done = records["transfer/b"], records["transfer/a"]
    assert failed.start is not None and failed.end is not None and failed.start <= failed.end
    assert failed.worker == done.worker and failed.worker is not None
    assert failed.cpu_s is not None and failed.cpu_s >= 0
    assert records["review/b"].state == "not run"
    assert [records[k].state for k in ("transfer/a", "review/a", "study")] == ["done", "done", "done"]
    assert given["study"] == [("a", "done"), ("b", "failed")]


def test_study_run_prints_a_bugs_traceback_and_not_bad_inputs(capsys):
    """A task that failed of a bug shows its traceback on stderr after the run; a bad input's
    failure stays its one line (in the status table), and a task that did its work says nothing."""
    from pipeline.cli_output import print_bugs
    from pipeline.jobs import Outcome
    from pipeline.jobs.status import StatusReport, StatusSummary, status_frame

    try:
        raise KeyError("frame")
    except KeyError as exc:
        trace = "".join(traceback.format_exception(exc)).rstrip()
    rows = [Outcome("s1", "P01", "actual", "segment", "failed", "KeyError: 'frame'", trace),
            Outcome("s2", "P02", "actual", "ingest", "failed", "error: actual.mp4: frame 3: bad"),
            Outcome("s3", "P03", None, "transfer", "done", detail="mean accuracy paper 0.9")]
    summary = StatusSummary({"failed": 2, "done": 1}, 3, ["P03"], [], True)
    print_bugs(StatusReport(Path("status.parquet"), status_frame(rows), summary))
    printed = capsys.readouterr()
    assert printed.out == ""
    first, *rest = printed.err.splitlines()
    assert first == "bug: segment P01 actual failed (a bug of the pipeline; please report it):"
    assert rest[0] == "Traceback (most recent call last):" and rest[-1] == "KeyError: 'frame'"
    assert "P02" not in printed.err and "P03" not in printed.err


def test_the_progress_display_shows_tasks_and_stages():
    """What the live display shows mid-run, rendered as the terminal would."""
    from rich.console import Console

    from pipeline.cli import StudyDisplay, study_progress
    from pipeline.jobs import Outcome, StudyProgress

    progress = study_progress()
    display = StudyDisplay(progress)
    state = StudyProgress(total=8, stages={"ingest": [0, 3], "detect": [0, 3], "transfer": [0, 2]})
    display.update(state, None)
    for stage in ("ingest", "ingest", "detect"):
        record = Outcome("P01", "P01", "canonical", stage, "done")
        state.count(record)
        display.update(state, record)
    screen = Console(record=True, width=100, file=io.StringIO())
    screen.print(progress.get_renderable())
    text = screen.export_text()
    assert "study: tasks" in text and "3/8" in text
    assert any("ingest (recordings)" in line and "2/3" in line for line in text.splitlines()), text
    assert any("transfer (sessions)" in line and "0/2" in line for line in text.splitlines()), text


def _slow_chunk(spec: ChunkSpec) -> int:
    start = time.thread_time()
    while time.thread_time() - start < 0.25:  # 0.25 s of CPU, however loaded the machine
        pass
    return spec.index


def _chunks_in_a_task(specs: list[ChunkSpec]) -> tuple[list[int], int, list[str], float]:
    from pipeline.jobs.cluster import DaskChunks

    chunks = DaskChunks()
    order = list(chunks(_slow_chunk, specs))
    return order, chunks.count, sorted(chunks.workers), chunks.cpu_s


def test_detect_chunks_are_dask_tasks_spread_over_the_workers():
    """A recording's chunks, submitted from inside its detect task, run on both workers (the
    waiting task gives its worker's thread up), come back in plan order, and their CPU time
    is counted (the status table's detect cpu_s)."""
    from distributed import Client, LocalCluster

    specs = [ChunkSpec(i, 10 * i, 10 * i + 10, i, i + 1) for i in range(6)]
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster, set_as_default=False) as client:
        order, count, workers, cpu_s = client.submit(_chunks_in_a_task, specs, pure=False).result()
        assert sorted(workers) == sorted(client.scheduler_info()["workers"])
    assert order == list(range(6)) and count == 6 and len(workers) == 2
    assert 6 * 0.25 <= cpu_s < 6 * 0.25 + 1.0
