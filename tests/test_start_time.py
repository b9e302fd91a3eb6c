"""MCAP log times start at the recording's wall-clock time: the manifest's start_time, else the
video's creation time from its container metadata, else the file's modification time (the
MCAP metadata says which); never 1970. Simulated sessions carry a seeded start_time."""

from __future__ import annotations

import datetime as dt
import os
from pathlib import Path

import av
import numpy as np

from pipeline.ingest import ingest_recording
from pipeline.io.mcap_video import iter_video_messages, read_recording_metadata
from pipeline.jobs import ingest_session
from pipeline.model.session import Simulated, load_session
from pipeline.simulate.session import manifest_text

CREATED = dt.datetime(2021, 5, 4, 10, 30, 15, tzinfo=dt.UTC)
MODIFIED = dt.datetime(2023, 11, 2, 8, 0, 0, tzinfo=dt.UTC)
NS = 1_000_000_000


def _video(path: Path, creation_time: str | None = None) -> Path:
    with av.open(str(path), "w") as out:
        if creation_time is not None:
            out.metadata["creation_time"] = creation_time
        stream = out.add_stream("libx264", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 64, "yuv420p"
        for i in range(5):
            image = np.full((64, 64, 3), 40 * i, dtype=np.uint8)
            out.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
        out.mux(stream.encode(None))
    stamp = MODIFIED.timestamp()
    os.utime(path, (stamp, stamp))
    return path


def _first_log_time(mcap: Path) -> int:
    return next(iter(iter_video_messages(mcap)))[0]


def _ns(moment: dt.datetime) -> int:
    return int(moment.timestamp()) * NS


def test_without_start_time_the_container_creation_time(tmp_path: Path) -> None:
    video = _video(tmp_path / "v.mp4", CREATED.strftime("%Y-%m-%dT%H:%M:%S.000000Z"))
    result = ingest_recording(video, tmp_path / "v.mcap", participant="P01", task="canonical",
                              start_time_ns=None)
    assert _first_log_time(result.path) == _ns(CREATED)
    assert read_recording_metadata(result.path, "start_time") == {
        "start_time_source": "video creation_time", "start_time_ns": str(_ns(CREATED))}


def test_without_creation_time_the_files_modification_time(tmp_path: Path) -> None:
    video = _video(tmp_path / "v.mkv")
    result = ingest_recording(video, tmp_path / "v.mcap", participant="P01", task="canonical",
                              start_time_ns=None)
    assert _first_log_time(result.path) == _ns(MODIFIED)
    assert read_recording_metadata(result.path, "start_time")["start_time_source"] == "file modification time"


def test_a_session_without_start_time_is_never_logged_in_1970(tmp_path: Path, study) -> None:
    session = tmp_path / "P01"
    session.mkdir()
    _video(session / "canonical.mp4")  # PyAV writes no creation_time of its own
    (session / "session.toml").write_text('participant = "P01"\n[recordings.canonical]\n'
                                          'video = "canonical.mp4"\n')
    (outcome,) = ingest_session(load_session(session, study), tmp_path / "out")
    assert outcome.status == "written", outcome
    assert _first_log_time(outcome.output) == _ns(MODIFIED)
    # the manifest's start_time wins, and says so
    (session / "session.toml").write_text('participant = "P01"\n[recordings.canonical]\n'
                                          'video = "canonical.mp4"\nstart_time = 2022-03-01T09:00:00Z\n')
    (outcome,) = ingest_session(load_session(session, study), tmp_path / "out")
    assert _first_log_time(outcome.output) == _ns(dt.datetime(2022, 3, 1, 9, tzinfo=dt.UTC))
    assert read_recording_metadata(outcome.output, "start_time")["start_time_source"] == (
        "start_time given (session.toml)")


def test_simulated_manifests_carry_a_seeded_start_time(tmp_path: Path, study) -> None:
    def starts(seed: int, user: int) -> dict[str, int | None]:
        folder = tmp_path / f"{seed}-{user}"
        folder.mkdir(exist_ok=True)
        (folder / "session.toml").write_text(manifest_text("P01", ("canonical", "actual"), Simulated(
            seed=seed, user_id=user)))
        recordings = load_session(folder, study, check_files=False).recordings
        return {task: recording.start_time_ns for task, recording in recordings.items()}

    first = starts(3, 1)
    assert first == starts(3, 1)  # deterministic
    assert first != starts(4, 1) and first != starts(3, 2)
    canonical, actual = first["canonical"], first["actual"]
    assert canonical is not None and actual is not None and actual > canonical
    assert dt.datetime.fromtimestamp(canonical / NS, dt.UTC).year == 2022
