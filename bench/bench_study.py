"""Benchmark `pipeline study run` on Dask: 8 simulated sessions, 2 workers against 1, same run.

Both runs start the CLI as a fresh process on a fresh OUT (cluster start-up included); CPU
time is that of every process of the run (client, nannies, workers). From the one-worker
run's status table come the per-stage costs (CPU seconds of the worker, so that the other
load on a shared machine does not inflate them) per minute of video; with the Dask overhead per
task measured here and an assumed shared-filesystem bandwidth they project what a study of
100 participants would take on 1, 8 and 64 workers (`projection`). Sessions are rendered
once and cached under .bench/study/ (size from BENCH_STUDY_SIZE, default 640x360).
"""

from __future__ import annotations

import heapq
import os
import resource
import shutil
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python bench/bench_study.py`
    sys.path.insert(0, str(ROOT))

from bench.common import print_rows, row  # noqa: E402
from pipeline.io.mcap_video import read_recording_metadata  # noqa: E402
from pipeline.model.session import Simulated  # noqa: E402
from pipeline.model.study import load_study  # noqa: E402

N_SESSIONS = 8
WIDTH, HEIGHT = (int(v) for v in os.environ.get("BENCH_STUDY_SIZE", "640x360").split("x"))
FPS = 30.0
CACHE = ROOT / ".bench" / "study"
STUDY_TOML = ROOT / "sessions" / "study.toml"
PARTICIPANTS = 100
PROJECTED_WORKERS = (1, 8, 64)
FS_BANDWIDTH_MB_S = 110.0   # assumed: the share every worker reads and writes, 1 Gbit/s in total
MCAP_PASSES = 7             # ingest writes the MCAP; detect and segment rewrite it (read + write each);
                            # detect and review read it


def _render(folder: Path, user_id: int) -> Path:
    from pipeline.simulate import simulate_session

    study = load_study(STUDY_TOML)
    return simulate_session(study, folder, user_id,
                            simulated=Simulated(seed=0, width=WIDTH, height=HEIGHT, fps=FPS))


def sessions() -> Path:
    """8 simulated sessions (both tasks as video), rendered once, two at a time."""
    root = CACHE / f"sessions-{WIDTH}x{HEIGHT}"
    todo = [(root / f"P{i:02d}", i) for i in range(1, N_SESSIONS + 1)
            if not (root / f"P{i:02d}" / "session.toml").is_file()]
    if todo:
        with ProcessPoolExecutor(max_workers=2) as pool:
            list(pool.map(_render, *zip(*todo, strict=True)))
    return root


@dataclass(frozen=True)
class Timed:
    wall_s: float
    cpu_s: float
    code: int
    status: pd.DataFrame


def study_run(folder: Path, out: Path, workers: int) -> Timed:
    """`pipeline study run` in a fresh process on a fresh OUT; CPU of it and its descendants."""
    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "CI": "1",
           "PYTHONPATH": os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH"))))}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "study", "run", str(folder), "--out",
                           str(out), "--workers", str(workers), "--study", str(STUDY_TOML)],
                          env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise RuntimeError(f"study run --workers {workers} exited {done.returncode}: {done.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return Timed(wall, cpu, done.returncode, pd.read_parquet(out / "study" / "status.parquet"))


def _noop(x: int = 0) -> int:
    return x


def dask_overhead(workers: int = 2, n: int = 400) -> tuple[float, float]:
    """(s per independent no-op task on `workers` workers, s per link of a dependent chain)."""
    import logging

    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR) as cluster, \
            Client(cluster) as client:
        client.gather(client.map(_noop, range(workers * 4), pure=False))  # warm up
        start = time.perf_counter()
        client.gather(client.map(_noop, range(n), pure=False))
        independent = (time.perf_counter() - start) * workers / n
        chain = client.submit(_noop, 0, pure=False)
        start = time.perf_counter()
        for _ in range(n // 4):
            chain = client.submit(_noop, chain, pure=False)
        chain.result()
        link = (time.perf_counter() - start) / (n // 4)
    return independent, link


@dataclass(frozen=True)
class Costs:
    """Measured per-stage costs (worker seconds) and sizes, per minute of video and per session."""

    per_minute: dict[str, float]      # ingest, detect, segment: CPU s per minute of video
    per_minute_wall: dict[str, float]  # the same from the tasks' wall time (waits for a core included)
    per_session: dict[str, float]     # transfer, review: CPU s per session
    study_s: float                    # the study tables task
    minutes: dict[str, float]         # task -> mean minutes of video per participant
    bytes_per_participant: float      # moved over the shared filesystem


def occupancy(status: pd.DataFrame) -> tuple[float, float]:
    """(busy share of the workers over the run's task span, CPU cores the workers got).

    A worker is busy while any of its tasks runs: the union of their intervals, since a detect
    task waiting for its chunk tasks overlaps them (and other tasks) on its worker."""
    ran = status[status.start.notna()]
    span = (ran.end.max() - ran.start.min()).total_seconds()
    busy = 0.0
    for _, tasks in ran.groupby("worker"):
        end = None
        for start, stop in sorted(zip(tasks.start, tasks.end, strict=True)):
            if end is None or start > end:
                busy += (stop - start).total_seconds()
                end = stop
            elif stop > end:
                busy += (stop - end).total_seconds()
                end = stop
    return float(busy / (ran.worker.nunique() * span)), float(ran.cpu_s.sum() / span)


def measure_costs(status: pd.DataFrame, folder: Path, out: Path) -> Costs:
    minutes: dict[str, list[float]] = {}
    io = 0.0
    per_recording = []
    for mcap in sorted(out.glob("*/*.mcap")):
        meta = read_recording_metadata(mcap)
        task = meta["task"]
        m = float(meta["duration_s"]) / 60
        minutes.setdefault(task, []).append(m)
        per_recording.append((meta["participant"], task, m))
        io += int(meta["source_bytes"]) + MCAP_PASSES * mcap.stat().st_size
    io += sum(p.stat().st_size for p in out.glob("*/review.rrd"))
    frame = pd.DataFrame(per_recording, columns=["participant", "recording", "minutes"])
    merged = status.merge(frame, on=["participant", "recording"], how="inner")
    per_minute = {stage: float(group.cpu_s.sum() / group.minutes.sum())
                  for stage, group in merged.groupby("stage")}
    per_minute_wall = {stage: float(group.duration_s.sum() / group.minutes.sum())
                       for stage, group in merged.groupby("stage")}
    sessions = status[status.recording.isna() & status.participant.notna()]
    per_session = {stage: float(group.cpu_s.mean()) for stage, group in sessions.groupby("stage")}
    study = float(status[status.stage == "study"].cpu_s.iloc[0])
    n = status.participant.nunique()
    return Costs(per_minute, per_minute_wall, per_session, study,
                 {t: sum(v) / len(v) for t, v in minutes.items()}, io / n)


def makespan(costs: Costs, participants: int, workers: int, overhead_s: float) -> float:
    """List scheduling of the study's graph on `workers` workers, longest recordings first.

    Each recording is one chain (ingest, detect, segment: it runs on one worker at a time; the
    detect chunks' spreading over workers is not modelled, so with fewer recordings than
    workers this overestimates);
    a session's transfer + review wait for both of its recordings; the study tables for all.
    Every task pays `overhead_s` (one scheduler round trip)."""
    chain = {task: m * sum(costs.per_minute[s] for s in ("ingest", "detect", "segment")) + 3 * overhead_s
             for task, m in costs.minutes.items()}
    tail = sum(costs.per_session.get(s, 0.0) for s in ("transfer", "review")) + 2 * overhead_s
    ready = [(-d, p, task) for p in range(participants) for task, d in chain.items()]
    heapq.heapify(ready)
    free = [0.0] * workers
    left = {p: len(chain) for p in range(participants)}
    finished = {p: 0.0 for p in range(participants)}
    tails: list[tuple[float, int]] = []  # (ready at, participant)
    end = 0.0
    while ready or tails:
        t = heapq.heappop(free)
        if tails and (not ready or tails[0][0] <= t):
            at, _ = heapq.heappop(tails)
            done = max(t, at) + tail
        else:
            d, p, _ = heapq.heappop(ready)
            done = t - d
            left[p] -= 1
            finished[p] = max(finished[p], done)
            if not left[p]:
                heapq.heappush(tails, (finished[p], p))
        end = max(end, done)
        heapq.heappush(free, done)
    return end + costs.study_s + overhead_s


def projection(costs: Costs, overhead_s: float) -> list[dict[str, Any]]:
    video_h = PARTICIPANTS * sum(costs.minutes.values()) / 60
    io_s = PARTICIPANTS * costs.bytes_per_participant / (FS_BANDWIDTH_MB_S * 1e6)
    rows = []
    for workers in PROJECTED_WORKERS:
        compute = makespan(costs, PARTICIPANTS, workers, overhead_s)
        total = max(compute, io_s)
        bound = "filesystem-bound" if io_s > compute else "compute-bound"
        rows.append(row(f"projection: {PARTICIPANTS} participants ({video_h:.1f} h of {WIDTH}x{HEIGHT} "
                        f"video), {workers} worker(s)", total / 60, "min",
                        baseline=f"{bound}; compute {compute / 60:.2g} min, shared-FS I/O "
                                 f"{io_s / 60:.2g} min at {FS_BANDWIDTH_MB_S:.0f} MB/s"))
    return rows


def run() -> list[dict[str, Any]]:
    folder = sessions()
    load_before = os.getloadavg()[0]
    one = study_run(folder, CACHE / "out-1", 1)
    two = study_run(folder, CACHE / "out-2", 2)
    load_after = os.getloadavg()[0]
    costs = measure_costs(one.status, folder, CACHE / "out-1")
    independent, link = dask_overhead()
    minutes = N_SESSIONS * sum(costs.minutes.values())
    rows = [
        row(f"study run, {N_SESSIONS} sessions ({minutes:.1f} min of {WIDTH}x{HEIGHT} video), 2 workers",
            two.wall_s, "s wall", baseline=f"--workers 1: {one.wall_s:.1f} s (load avg {load_before:.1f} "
            f"before, {load_after:.1f} after)", ratio=one.wall_s / two.wall_s, target="≥ 1.7×"),
        row("study run CPU time, all processes, 2 workers", two.cpu_s, "s",
            baseline=f"--workers 1: {one.cpu_s:.1f} s", ratio=two.cpu_s / one.cpu_s),
    ]
    (busy1, cores1), (busy2, cores2) = occupancy(one.status), occupancy(two.status)
    rows.append(row("workers busy (task time / workers × span), 2 workers", 100 * busy2, "%",
                    baseline=f"--workers 1: {100 * busy1:.0f} %"))
    rows.append(row("CPU cores the workers got (task CPU / span), 2 workers", cores2, "cores",
                    baseline=f"--workers 1: {cores1:.2f} cores (the rest went to other load)",
                    ratio=cores2 / cores1))
    for stage in ("ingest", "detect", "segment"):
        rows.append(row(f"per-stage cost: {stage} ({WIDTH}x{HEIGHT}, 1 worker)", costs.per_minute[stage],
                        "CPU s/min of video",
                        baseline=f"wall {costs.per_minute_wall[stage]:.2f} s/min (waiting for a core incl.)"))
    for stage in ("transfer", "review"):
        rows.append(row(f"per-stage cost: {stage}", costs.per_session[stage], "CPU s/session"))
    rows.append(row("Dask overhead per task: independent tasks, 2 workers", independent * 1e3, "ms",
                    baseline=f"per link of a dependent chain: {link * 1e3:.1f} ms"))
    rows.append(row("shared-FS traffic per participant (source + 7 MCAP passes + review)",
                    costs.bytes_per_participant / 1e6, "MB"))
    return rows + projection(costs, max(independent, link))


if __name__ == "__main__":
    print_rows(run())
