"""Detection in chunks: the plan, worker-count independence, the chunk API in other processes,
spilled chunks and streamed tables, and workers that never outlive the command."""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import psutil
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from mcap.writer import Writer
from mcap_protobuf.writer import Writer as ProtobufWriter

from pipeline.cli import main
from pipeline.detect import (
    ChunkResult,
    ChunkSpec,
    DetectResult,
    detect_chunk,
    detect_recording,
    merge_chunks,
    plan_chunks,
    write_detections,
)
from pipeline.detect.pool import run_chunks
from pipeline.detect.search import SearchStats, TagSearch, make_detector
from pipeline.detect.spill import SpilledChunks, sweep_stale
from pipeline.io.layout import VIDEO_TOPIC
from pipeline.io.tables import SchemaViolation, TableWriter, read_provenance, table_schema
from pipeline.model.errors import InputError
from pipeline.model.study import Study
from tests.builders import ingested_with_short_chunks

ROOT = Path(__file__).resolve().parents[1]
IDR, P_SLICE = b"\x00\x00\x00\x01\x65\x88", b"\x00\x00\x00\x01\x41\x9a"   # NAL types 5 and 1
CHUNK_S = 2.0   # short chunks: a 12 s clip gives several, so 2 and 3 workers share them unevenly


def fake_video(path: Path, times_ms: list[int], keyframes: set[int]) -> Path:
    """An MCAP whose /overhead/video samples are just a NAL header (enough to plan, not to decode)."""
    with path.open("wb") as handle:
        writer = ProtobufWriter(handle)
        for i, t in enumerate(times_ms):
            message = CompressedVideo(format="h264", data=IDR if i in keyframes else P_SLICE)
            message.timestamp.FromNanoseconds(t * 1_000_000)
            writer.write_message(VIDEO_TOPIC, message, log_time=t * 1_000_000, publish_time=t * 1_000_000)
        writer.finish()
    return path


def _starts(specs: list[ChunkSpec]) -> list[int]:
    return [s.start_frame for s in specs]


def test_plan_cuts_at_the_first_keyframe_after_each_multiple_of_chunk_s(tmp_path: Path) -> None:
    # 100 ms frames (0..4.9 s), a keyframe every 7th frame: 0, 0.7, 1.4, 2.1, 2.8, 3.5, 4.2, 4.9 s
    times = [100 * i for i in range(50)]
    path = fake_video(tmp_path / "v.mcap", times, set(range(0, 50, 7)))
    specs = plan_chunks(path, chunk_s=1.0)
    # first keyframe at or after 1 s: frame 14 (1.4 s); 2 s: 21; 3 s: 35; 4 s: 42 (4.2 s)
    assert _starts(specs) == [0, 14, 21, 35, 42]
    assert [(s.start_frame, s.stop_frame) for s in specs] == [(0, 14), (14, 21), (21, 35), (35, 42), (42, 50)]
    assert [s.start_ns for s in specs] == [0, 1_400_000_000, 2_100_000_000, 3_500_000_000, 4_200_000_000]
    assert [s.stop_ns for s in specs] == [1_400_000_000, 2_100_000_000, 3_500_000_000, 4_200_000_000,
                                          4_900_000_001]
    assert [s.index for s in specs] == list(range(5))
    # longer chunks, and one chunk when the only keyframe is the first frame
    assert _starts(plan_chunks(path, chunk_s=2.0)) == [0, 21, 42]
    only_first = fake_video(tmp_path / "one.mcap", times, {0})
    assert [(s.start_frame, s.stop_frame) for s in plan_chunks(only_first, chunk_s=1.0)] == [(0, 50)]
    # a GOP longer than chunk_s: the boundaries it swallows are skipped, not doubled
    long_gop = fake_video(tmp_path / "gop.mcap", times, {0, 35})
    assert _starts(plan_chunks(long_gop, chunk_s=1.0)) == [0, 35]
    # a keyframe logged at the same time as the frame before cannot start a chunk
    tied = times[:20] + [times[19]] + times[21:]
    assert _starts(plan_chunks(fake_video(tmp_path / "tie.mcap", tied, {0, 10, 20, 30}), chunk_s=1.0)) \
        == [0, 10, 30]
    spec = specs[1]
    assert pickle.loads(pickle.dumps(spec)) == spec
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.start_frame = 3  # type: ignore[misc]
    with pytest.raises(ValueError, match="chunk_s must be positive"):
        plan_chunks(path, chunk_s=0.0)


def test_plan_of_an_empty_video_channel_is_an_input_error(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    with path.open("wb") as handle:
        writer = Writer(handle)
        writer.start()
        writer.register_channel(VIDEO_TOPIC, "protobuf", writer.register_schema(
            "foxglove.CompressedVideo", "protobuf", b""))
        writer.finish()
    with pytest.raises(InputError, match=f"{path}: {VIDEO_TOPIC}: the video channel has no frames"):
        plan_chunks(path)


@pytest.fixture(scope="module")
def config(study: Study):
    return dataclasses.replace(study.detector, chunk_s=CHUNK_S)


@pytest.fixture(scope="module")
def by_workers(rendered_canonical: Path, study: Study, config) -> dict[int, DetectResult]:
    return {w: detect_recording(rendered_canonical, study, task="canonical", participant="P02",
                                config=config, workers=w) for w in (1, 2, 3)}


def _same(a: DetectResult, b: DetectResult) -> None:
    pd.testing.assert_frame_equal(a.detections, b.detections)
    assert a.quality == b.quality
    assert a.homographies == b.homographies
    assert np.array_equal(a.frame_times_ns, b.frame_times_ns)


def test_detections_are_identical_for_1_2_and_3_workers(by_workers: dict[int, DetectResult],
                                                        rendered_canonical: Path, study: Study) -> None:
    plan = plan_chunks(rendered_canonical, chunk_s=CHUNK_S)
    one = by_workers[1]
    assert len(plan) >= 5 and one.quality["search"]["chunks"] == len(plan)
    assert one.quality["frames"] == plan[-1].stop_frame and one.quality["accepted"] > 1000
    assert one.quality["video_damage"]["undecodable_frames"] == 0
    _same(one, by_workers[2])
    _same(one, by_workers[3])
    # the chunk length is what the result depends on: another one moves the tracking restarts
    longer = detect_recording(rendered_canonical, study, task="canonical", participant="P02",
                              config=dataclasses.replace(study.detector, chunk_s=5.0), workers=2)
    assert longer.quality["search"]["chunks"] < len(plan)
    assert longer.quality["search"] != one.quality["search"]


def _chunk_in_daemon(args: tuple) -> None:  # pragma: no cover (runs in the child)
    connection, mcap, spec, study, config = args
    connection.send(detect_chunk(mcap, spec, study, task="canonical", config=config))
    connection.close()


def test_chunk_api_in_daemonic_processes_out_of_order(rendered_canonical: Path, study: Study, config,
                                                      by_workers: dict[int, DetectResult]) -> None:
    """As a Dask worker would run it: each chunk in a daemonic process (which may not start
    processes of its own), results pickled back, arriving in any order; merged, the same."""
    plan = plan_chunks(rendered_canonical, chunk_s=config.chunk_s)
    ctx = mp.get_context("fork")
    results: dict[int, ChunkResult] = {}
    for spec in reversed(plan):
        mine, theirs = ctx.Pipe()
        process = ctx.Process(target=_chunk_in_daemon, daemon=True,
                              args=((theirs, rendered_canonical, spec, study, config),))
        process.start()
        results[spec.index] = mine.recv()
        process.join(timeout=60)
        assert process.exitcode == 0
    chunks = [pickle.loads(pickle.dumps(results[s.index])) for s in plan]
    assert all(c.spec == s and len(c.times_ns) == s.frames for c, s in zip(chunks, plan, strict=True))
    merged = merge_chunks(rendered_canonical, chunks, study, task="canonical", participant="P02",
                          config=config)
    _same(merged, by_workers[1])
    with pytest.raises(ValueError, match="not a whole plan in order"):
        merge_chunks(rendered_canonical, chunks[::-1], study, task="canonical", participant="P02",
                     config=config)
    with pytest.raises(ValueError, match="not a whole plan in order"):
        merge_chunks(rendered_canonical, chunks[1:], study, task="canonical", participant="P02",
                     config=config)


def test_chunks_in_threads_of_one_process(rendered_canonical: Path, study: Study, config,
                                         by_workers: dict[int, DetectResult]) -> None:
    """A Dask worker with several threads runs chunks side by side: each thread gets its own
    detector (they are not thread-safe), and every chunk comes out as in the 1-worker run."""
    plan = plan_chunks(rendered_canonical, chunk_s=config.chunk_s)[:4]
    with ThreadPoolExecutor(max_workers=2) as pool:
        chunks = list(pool.map(lambda s: detect_chunk(rendered_canonical, s, study, task="canonical",
                                                      config=config), plan))
    for ours, theirs in zip(chunks, by_workers[1].chunks, strict=False):
        assert ours.spec == theirs.spec and ours.stats == theirs.stats
        assert np.array_equal(ours.ids, theirs.ids) and np.array_equal(ours.values, theirs.values)


def test_a_chunk_that_does_not_match_its_plan_is_an_input_error(rendered_canonical: Path, study: Study,
                                                               config) -> None:
    plan = plan_chunks(rendered_canonical, chunk_s=config.chunk_s)
    moved = dataclasses.replace(plan[2], start_frame=plan[2].start_frame + 1,
                                start_ns=int(plan[2].start_ns) + 33_366_667)
    with pytest.raises(InputError, match="does not start at a keyframe"):
        detect_chunk(rendered_canonical, moved, study, task="canonical", config=config)
    error = InputError(rendered_canonical, "frame 3", "undecodable")
    assert str(pickle.loads(pickle.dumps(error))) == str(error)


def _failing_job(spec: ChunkSpec, progress) -> ChunkResult:  # runs in a worker
    if spec.index == 2:
        raise InputError("v.mcap", f"frame {spec.start_frame}", "undecodable video")
    if spec.index > 2:
        time.sleep(60)   # the run must not wait for these
    progress(spec.frames)
    return ChunkResult(spec, np.arange(spec.frames, dtype=np.int64), *(np.zeros(0, np.int64),) * 3,
                       np.zeros((0, 11)), SearchStats())


def test_the_first_worker_error_stops_the_run_and_its_workers() -> None:
    specs = [ChunkSpec(k, 10 * k, 10 * k + 10, k, k + 1) for k in range(8)]
    done: list[ChunkResult] = []
    before = set(_live_children())  # what earlier tests left running (e.g. a resource tracker)
    start = time.monotonic()
    with pytest.raises(InputError, match=r"^v.mcap: frame 20: undecodable video$"), \
            contextlib.closing(run_chunks(_failing_job, specs, workers=2)) as results:
        done.extend(results)
    assert time.monotonic() - start < 30
    # chunks 0 and 1 may or may not have come back before chunk 2 failed; none after it did
    assert [c.spec.index for c in done] in ([], [0], [0, 1])
    assert set(_live_children()) - before == set()
    # stopping early (the caller's own error) stops the workers too
    results = run_chunks(_failing_job, specs[:2] + specs[3:], workers=2)
    assert next(results).spec.index == 0
    results.close()
    assert set(_live_children()) - before == set()


def test_the_parent_sleeps_while_a_later_chunk_waits_for_the_first(monkeypatch: pytest.MonkeyPatch,
                                                                    tmp_path: Path) -> None:
    """Chunk 1 ends first; chunk 0 then runs on for a second. The parent waits for it in
    POLL_S steps, not in a loop that takes a core from the workers (as it did: its wait
    returned at once while any later chunk was done)."""
    import pipeline.detect.pool as pool

    calls = 0
    real_wait = pool.wait

    def counted(*args, **kwargs):
        nonlocal calls
        calls += 1
        return real_wait(*args, **kwargs)

    monkeypatch.setattr(pool, "wait", counted)
    done_first = tmp_path / "chunk-1-done"

    def job(spec: ChunkSpec, progress) -> ChunkResult:  # runs in a worker
        if spec.index == 1:
            done_first.touch()
        else:
            deadline = time.monotonic() + 30
            while not done_first.exists() and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(1.0)   # chunk 1 is done all this while
        return ChunkResult(spec, np.arange(spec.frames, dtype=np.int64), *(np.zeros(0, np.int64),) * 3,
                           np.zeros((0, 11)), SearchStats())

    specs = [ChunkSpec(k, 10 * k, 10 * k + 10, k, k + 1) for k in range(2)]
    start = time.monotonic()
    with contextlib.closing(run_chunks(job, specs, workers=2)) as results:
        assert [r.spec.index for r in results] == [0, 1]
    elapsed = time.monotonic() - start
    assert done_first.exists() and elapsed >= 1.0
    # one wait per POLL_S at most, and one per completion; a spinning loop makes thousands
    assert calls <= elapsed / pool.POLL_S + 5, (calls, elapsed)


@pytest.mark.main_thread  # signal handlers in this process
def test_ctrl_c_while_the_workers_start_stops_the_run_cleanly(monkeypatch: pytest.MonkeyPatch) -> None:
    """The signal waits until the pool is up, then stops the run like any Ctrl-C: no traceback
    of the pool's own, no worker left."""
    from tests.builders import interrupt_pool_start

    # no failing chunk (index 2): whenever the workers get to their chunks, only the interrupt
    # can stop the run, and it must do so before the 60 s chunks (index > 2) end
    specs = [ChunkSpec(k, 10 * k, 10 * k + 10, k, k + 1) for k in (0, 1, 3, 4)]
    before = set(_live_children())
    interrupt_pool_start(monkeypatch)
    start = time.monotonic()
    with pytest.raises(KeyboardInterrupt), \
            contextlib.closing(run_chunks(_failing_job, specs, workers=2)) as results:
        list(results)
    assert time.monotonic() - start < 30
    assert set(_live_children()) - before == set()


def _live_children() -> list[psutil.Process]:
    return [c for c in psutil.Process().children(recursive=True) if c.status() != psutil.STATUS_ZOMBIE]


def test_spilled_chunks_give_the_same_result_and_are_removed(rendered_canonical: Path, study: Study, config,
                                                             by_workers: dict[int, DetectResult],
                                                             tmp_path: Path) -> None:
    result = detect_recording(rendered_canonical, study, task="canonical", participant="P02", config=config,
                              workers=2, spill_dir=tmp_path)
    (folder,) = tmp_path.glob(".canonical.detect-chunks.*")
    assert len(list(folder.glob("*.npz"))) == result.quality["search"]["chunks"]
    _same(result, by_workers[1])
    result.close()
    assert list(tmp_path.iterdir()) == []


def test_only_stale_spill_folders_of_this_host_are_swept(tmp_path: Path) -> None:
    live = SpilledChunks(tmp_path, "actual")   # this process: alive
    dead_pid = _dead_pid()
    host = live.path.name.split("@")[1].split(".")[0]
    stale = tmp_path / f".actual.detect-chunks.{dead_pid}@{host}.abc123"
    elsewhere = tmp_path / f".actual.detect-chunks.{dead_pid}@{host}x.abc123"   # another host
    other_stem = tmp_path / f".canonical.detect-chunks.{dead_pid}@{host}.abc123"
    user_file = tmp_path / ".actual.detect-chunks.notes"
    for folder in (stale, elsewhere, other_stem):
        folder.mkdir()
    user_file.write_text("not ours")
    assert sweep_stale(tmp_path, "actual") == [stale]
    assert live.path.is_dir() and elsewhere.is_dir() and other_stem.is_dir() and user_file.is_file()
    again = SpilledChunks(tmp_path, "canonical")   # a new spill sweeps first
    assert not other_stem.exists()
    for spill in (live, again):
        spill.close()
        assert not spill.path.exists()


def _dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def as_written(path: Path, like: pd.DataFrame) -> pd.DataFrame:
    """The file's rows with its categoricals as the strings they encode (the dtypes of `like`)."""
    back = pd.read_parquet(path)
    return back.astype({c: like[c].dtype for c in back if isinstance(back[c].dtype, pd.CategoricalDtype)})


def test_table_writer_streams_row_groups_and_checks_each_batch(tmp_path: Path,
                                                               by_workers: dict[int, DetectResult]) -> None:
    result = by_workers[2]
    path = tmp_path / "d.parquet"
    with TableWriter("detections", path, provenance={"stage": "test"}, rows_per_group=1000) as writer:
        for table in result.tables():
            writer.write(table)
    parquet = pq.ParquetFile(path)
    sizes = [parquet.metadata.row_group(i).num_rows for i in range(parquet.num_row_groups)]
    assert len(sizes) > 2 and all(n >= 1000 for n in sizes[:-1])
    assert sum(sizes) == result.quality["detections"]
    assert read_provenance(path) == {"stage": "test"}
    pd.testing.assert_frame_equal(as_written(path, result.detections), result.detections)
    first = result.table(0)
    bad = first.set_column(0, "participant", pa.nulls(first.num_rows, pa.string()))
    with pytest.raises(SchemaViolation, match="'participant' has .* null"), \
            TableWriter("detections", tmp_path / "bad.parquet") as writer:
        writer.write(bad)
    assert pq.read_schema(path).remove_metadata().equals(table_schema("detections").remove_metadata())


def test_write_detections_streams_the_parquet_and_fails_before_touching_the_mcap(
        rendered_canonical: Path, by_workers: dict[int, DetectResult], tmp_path: Path) -> None:
    result = by_workers[3]
    mcap = tmp_path / "canonical.mcap"
    shutil.copy(rendered_canonical, mcap)
    before = mcap.read_bytes()
    broken = dataclasses.replace(result, participant=None)  # type: ignore[arg-type]
    with pytest.raises(SchemaViolation):
        write_detections(mcap, broken, tmp_path / "d.parquet", provenance={})
    assert mcap.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["canonical.mcap"]
    write_detections(mcap, result, tmp_path / "d.parquet", provenance={"stage": "detect"})
    pd.testing.assert_frame_equal(as_written(tmp_path / "d.parquet", result.detections), result.detections)


def test_channels_made_in_a_child_write_the_same_recording(rendered_canonical: Path,
                                                           by_workers: dict[int, DetectResult],
                                                           tmp_path: Path) -> None:
    """With workers, the channels' messages are encoded in a child process beside the rewrite:
    the MCAP is the same, byte for byte."""
    written = {}
    for workers in (1, 2):
        mcap = tmp_path / f"{workers}.mcap"
        shutil.copy(rendered_canonical, mcap)
        write_detections(mcap, by_workers[2], tmp_path / f"{workers}.parquet", provenance={},
                         workers=workers)
        written[workers] = mcap.read_bytes()
    assert written[1] == written[2] != rendered_canonical.read_bytes()


# ------------------------------------------------------------------ workers never outlive the command


@pytest.fixture(scope="module")
def session(rendered_canonical: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A one-recording session, ingested (OUT/P02/canonical.mcap), and a study with 1 s chunks."""
    return ingested_with_short_chunks(rendered_canonical, tmp_path_factory.mktemp("kill"))


def _detect(session: dict[str, Path], out: Path, trace: Path | None = None) -> subprocess.Popen:
    shutil.copytree(session["out"], out)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CI": "1"}
    if trace is not None:   # every decoded frame: "<pid> detect.frame <mcap>" (pipeline/io/faults.py)
        env["PIPELINE_FAULT_TRACE"] = str(trace)
    return subprocess.Popen([sys.executable, "-m", "pipeline.cli", "detect", str(session["session"]),
                             "--out", str(out), "--study", str(session["study"]), "--workers", "2"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _workers_of(process: subprocess.Popen, trace: Path, timeout: float = 120.0) -> list[psutil.Process]:
    """Poll (not sleep a fixed time) until the command has two worker processes and one of
    them has decoded a frame of its chunk (the run has most of its chunks ahead of it)."""
    parent = psutil.Process(process.pid)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert process.poll() is None, f"detect ended before its workers were seen: {process.communicate()}"
        children = [c for c in parent.children(recursive=True) if c.status() != psutil.STATUS_ZOMBIE]
        decoding = {int(line.split()[0]) for line in _lines(trace) if " detect.frame " in line}
        if len(children) >= 2 and decoding & {c.pid for c in children}:
            return children
        time.sleep(0.02)
    raise AssertionError("no worker processes appeared")


def _lines(path: Path) -> list[str]:
    try:
        return path.read_text().splitlines()
    except FileNotFoundError:
        return []


def _gone(processes: list[psutil.Process], timeout: float = 15.0) -> list[psutil.Process]:
    _gone_, alive = psutil.wait_procs(processes, timeout=timeout)
    return [p for p in alive if p.status() != psutil.STATUS_ZOMBIE]


@pytest.mark.parametrize("how", ["SIGKILL", "SIGTERM", "SIGINT"])
def test_workers_end_with_the_command(session: dict[str, Path], tmp_path: Path, how: str) -> None:
    out = tmp_path / "out"
    process = _detect(session, out, trace=tmp_path / "trace")
    workers = _workers_of(process, tmp_path / "trace")
    process.send_signal(getattr(signal, how))
    code = process.wait(timeout=60)
    assert _gone(workers) == [], f"workers outlived the command after {how}"
    leftovers = sorted(p.name for p in (out / "P02").iterdir())
    if how == "SIGKILL":
        assert code == -signal.SIGKILL
        # the next run sweeps the dead run's chunk folder and finishes
        assert any(".detect-chunks." in name for name in leftovers)
        assert main(["detect", str(session["session"]), "--out", str(out),
                     "--study", str(session["study"])]) == 0
        assert sorted(p.name for p in (out / "P02").iterdir()) == [
            "canonical.detect.json", "canonical.detections.parquet", "canonical.mcap"]
    else:
        _stdout, stderr = process.communicate()
        assert code == (143 if how == "SIGTERM" else 130), stderr
        assert "Traceback" not in stderr
        assert stderr.strip().splitlines()[-1:] == ["interrupted"]
        assert leftovers == ["canonical.mcap"], "a stopped run leaves no temporary files"


def _tag_frames(hidden: range, frames: int) -> list[np.ndarray]:
    """Frames with tags 1 and 2 always in view and tag 3 covered during `hidden`."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    base = np.full((360, 480), 150, np.uint8)
    covered = base.copy()
    for tag, (x, y) in {1: (60, 60), 2: (300, 60), 3: (180, 220)}.items():
        marker = cv2.resize(cv2.aruco.generateImageMarker(dictionary, tag, 8), (64, 64),
                            interpolation=cv2.INTER_NEAREST)
        patch = cv2.copyMakeBorder(np.where(marker > 127, 235, 25).astype(np.uint8), 8, 8, 8, 8,
                                   cv2.BORDER_CONSTANT, value=235)
        base[y:y + 80, x:x + 80] = patch
        if tag != 3:
            covered[y:y + 80, x:x + 80] = patch
    return [covered if f in hidden else base for f in range(frames)]


def _first_sighting(start: int, images: list[np.ndarray], after: int, **config: int) -> int:
    """The first frame >= `after` in which a search begun at frame `start` sees tag 3."""
    detector = make_detector(2.0, 0.0, True, sharpening=0.25, threads=1)
    search = TagSearch(full=detector, roi=detector, wanted=frozenset({1, 2, 3}), **config)
    for frame in range(start, len(images)):
        found = search.detect(images[frame], frame)
        if frame >= after and 3 in found.ids:
            return frame
    raise AssertionError("tag 3 never seen again")


def test_a_tag_hidden_when_a_chunk_starts_is_looked_for_as_a_lost_one() -> None:
    """A chunk's search starts without tracks, so a part covered by the hand at its start is
    not a lost tag but an unknown one. It must still get a full pass every `lost_full_every`
    frames (not only every `full_every`): that gap once made step ends up to 1 s late."""
    config = {"full_every": 30, "lost_full_every": 10, "min_full_gap": 5}
    reappears = 47
    images = _tag_frames(range(20, reappears), 70)
    whole = _first_sighting(0, images, reappears, **config)
    chunk = _first_sighting(30, images, reappears, **config)   # a chunk starting while it is covered
    assert whole == reappears   # a lost tag's crop stays where it was last seen
    # the chunk's full passes come at 30 (its first frame), 40, 50: tag 3 at 50, not at 60
    assert reappears <= chunk < reappears + config["lost_full_every"]
    assert chunk == 50
