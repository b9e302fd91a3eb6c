"""Video ingest into MCAP: remux, transcode, metadata, bad input, Rerun compatibility."""

from __future__ import annotations

import os
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
from mcap.reader import make_reader

from pipeline import __version__
from pipeline.ingest.stage import Intrinsics, ingest_recording
from pipeline.io.annexb import nal_units
from pipeline.io.encoder_threads import transcode_threads
from pipeline.io.mcap_video import iter_decoded_messages, iter_video_messages, read_recording_metadata
from pipeline.io.provenance import sha256_file
from pipeline.model.errors import InputError
from pipeline.review.viewer import rerun_binary
from tests.video_fixtures import (
    annexb_source_packets,
    decode_h264,
    garbage,
    pattern,
    truncate,
    vfr_pts,
    write_image_folder,
    write_video,
)

START_NS = 1_700_000_000_123_456_789
FRAMES = 72


@pytest.fixture(scope="module")
def videos(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("videos")
    tb = Fraction(1, 90_000)
    made = {
        "h264_mp4": write_video(d / "h264.mp4"),
        "h264_mkv": write_video(d / "h264.mkv"),
        "h264_avi": write_video(d / "h264.avi", frames=40),
        "h265_mkv": write_video(d / "h265.mkv", codec="libx265", frames=48),
        "vfr_mp4": write_video(d / "vfr.mp4", pts=vfr_pts(48, tb), time_base=tb, frames=48),
        "bframes_mp4": write_video(d / "bframes.mp4", bframes=3, frames=48),
        "mjpeg_avi": write_video(d / "mjpeg.avi", codec="mjpeg", frames=30),
        "images": write_image_folder(d / "images", frames=24),
        "mpeg4_avi": write_video(d / "mpeg4.avi", codec="mpeg4", frames=8),
        "garbage": garbage(d / "garbage.mp4"),
    }
    # moov first, so the first half is a readable prefix with a cut-off packet at the end.
    fast = write_video(d / "fast.mp4", container_options={"movflags": "faststart"})
    made["fast_mp4"] = fast
    made["truncated_mp4"] = truncate(fast, d / "truncated.mp4")
    made["truncated_mkv"] = truncate(made["h264_mkv"], d / "truncated.mkv")
    made["truncated_no_index_mp4"] = truncate(made["h264_mp4"], d / "truncated_nomoov.mp4")
    return made




def nal_types(data: bytes, hevc: bool) -> set[int]:
    assert data.startswith((b"\x00\x00\x00\x01", b"\x00\x00\x01")), "not Annex B"
    return {t for t, _ in nal_units(data, "h265" if hevc else "h264")}


def run_rerun(*args: str) -> subprocess.CompletedProcess[str]:
    """The installed SDK's `rerun` (whichever environment runs the suite, not only `.venv`)."""
    binary = rerun_binary()
    assert binary is not None, "rerun-sdk installs a `rerun` executable"
    env = {**os.environ, "CI": "1"}  # CI=1 keeps Rerun's analytics off
    return subprocess.run([binary, *args], capture_output=True, text=True, env=env,
                          timeout=60, check=False)




def ingest(source: Path, tmp_path: Path, **kwargs) -> object:
    return ingest_recording(source, tmp_path / "out.mcap", participant="P07", task="gearbox",
                            **kwargs)


# --------------------------------------------------------------------------- remux path


@pytest.mark.parametrize("name,codec", [("h264_mp4", "h264"), ("h264_mkv", "h264"),
                                        ("h265_mkv", "h265"), ("vfr_mp4", "h264")])
def test_remux_messages_equal_annexb_source_packets(videos, tmp_path, name, codec):
    result = ingest(videos[name], tmp_path, start_time_ns=START_NS)
    expected = annexb_source_packets(videos[name])
    messages = list(iter_video_messages(result.path))

    assert not result.transcoded and result.transcode_reason is None
    assert result.codec == codec and result.frames == len(expected) == len(messages)
    assert [m.data for _, m in messages] == [data for _, data, _ in expected]
    assert [t for t, _ in messages] == [START_NS + ns for ns, _, _ in expected]
    for log_time, message in messages:
        assert message.timestamp.ToNanoseconds() == log_time
        assert message.frame_id == "overhead" and message.format == codec


def test_remux_log_and_publish_time_equal(videos, tmp_path):
    result = ingest(videos["h264_mp4"], tmp_path, start_time_ns=START_NS)
    with open(result.path, "rb") as handle:
        records = list(make_reader(handle).iter_messages(topics=["/overhead/video"]))
    assert records and all(m.log_time == m.publish_time for _, _, m in records)
    assert records[0][2].log_time == START_NS


@pytest.mark.parametrize("name,hevc", [("h264_mp4", False), ("h264_mkv", False),
                                       ("h264_avi", False), ("h265_mkv", True)])
def test_every_keyframe_carries_parameter_sets(videos, tmp_path, name, hevc):
    result = ingest(videos[name], tmp_path)
    keyframe_types = range(16, 24) if hevc else (5,)   # HEVC IRAP (BLA/IDR/CRA); H.264 IDR
    required = {32, 33, 34} if hevc else {7, 8}
    keyframes = 0
    for _, message in iter_video_messages(result.path):
        types = nal_types(message.data, hevc)
        if types & set(keyframe_types):
            keyframes += 1
            assert required <= types, f"keyframe lacks parameter sets: {sorted(types)}"
    assert keyframes >= 2  # the fixtures have a keyframe every second


def test_avi_annexb_payload_kept_and_parameter_sets_prepended(videos, tmp_path):
    """AVI H.264 is already Annex B with SPS/PPS only in extradata: we prepend, never alter."""
    result = ingest(videos["h264_avi"], tmp_path)
    expected = annexb_source_packets(videos["h264_avi"])
    messages = [m.data for _, m in iter_video_messages(result.path)]
    assert len(messages) == len(expected) == 40
    assert all(got.endswith(want) for got, (_, want, _) in zip(messages, expected, strict=True))
    assert len(decode_h264(messages)) == 40


def test_vfr_timestamps_follow_pts_not_header_rate(videos, tmp_path):
    result = ingest(videos["vfr_mp4"], tmp_path)
    times = [t for t, _ in iter_video_messages(result.path)]
    want = [round(p * Fraction(1, 90_000) * 10**9) for p in vfr_pts(48)]
    assert times == want
    assert len(set(np.diff(times))) > 1  # really irregular
    with av.open(str(videos["vfr_mp4"])) as container:
        stream = container.streams.video[0]
        container_duration = float(stream.duration * stream.time_base)
    assert result.duration_s == pytest.approx(container_duration, abs=1e-6)


def test_chunks_stored_uncompressed_about_one_second_with_summary(videos, tmp_path):
    result = ingest(videos["h264_mp4"], tmp_path)   # 2.4 s of video
    with open(result.path, "rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None and summary.statistics.message_count == FRAMES
    chunks = summary.chunk_indexes
    assert len(chunks) >= 3
    assert all(c.compression == "" for c in chunks)  # video: zstd would cost time and save nothing
    assert sum(c.uncompressed_size for c in chunks) == sum(c.compressed_size for c in chunks)
    assert all(c.message_end_time - c.message_start_time <= 1_000_000_000 for c in chunks)


def test_mcap_size_within_five_percent_of_source(videos, tmp_path):
    source = videos["h264_mp4"]
    assert source.stat().st_size > 300_000  # realistic bitrate, so overhead is meaningful
    result = ingest(source, tmp_path)
    assert result.mcap_bytes == result.path.stat().st_size
    assert result.source_bytes == source.stat().st_size
    assert result.mcap_bytes <= 1.05 * result.source_bytes


def test_progress_reports_frames_and_total(videos, tmp_path):
    calls: list[tuple[int, int | None]] = []
    ingest(videos["h264_mp4"], tmp_path, progress=lambda done, total: calls.append((done, total)))
    assert len(calls) >= 5
    assert calls[-1] == (FRAMES, FRAMES)
    assert [done for done, _ in calls] == sorted(done for done, _ in calls)


# --------------------------------------------------------------------------- transcode path


def no_reordering(samples: list[bytes]) -> tuple[int, bool]:
    """Decode; frames must come out in feed order (no B-frames) -> (count, in_order)."""
    frames = decode_h264(samples)
    pts = [f.pts for f in frames]
    return len(frames), pts == sorted(pts) == list(range(len(samples)))


@pytest.mark.parametrize("name,frames,reason", [("bframes_mp4", 48, "B-frames"),
                                                ("mjpeg_avi", 30, "mjpeg"),
                                                ("images", 24, "image")])
def test_transcoded_sources(videos, tmp_path, name, frames, reason):
    result = ingest(videos[name], tmp_path)
    samples = [m.data for _, m in iter_video_messages(result.path)]
    meta = read_recording_metadata(result.path)

    assert result.transcoded and reason in result.transcode_reason
    assert meta["transcoded"] == "true" and reason in meta["transcode_reason"]
    assert result.codec == "h264" and result.frames == frames == len(samples)
    count, in_order = no_reordering(samples)
    assert count == frames and in_order
    keyframes = [s for s in samples if 5 in nal_types(s, hevc=False)]
    assert len(keyframes) >= frames // 30 + 1  # one a second
    assert all({7, 8} <= nal_types(s, hevc=False) for s in keyframes)


def test_the_transcode_gives_x264_its_frame_threads(videos, tmp_path):
    """What x264 was given, from the settings it writes into the stream (an SEI message); which
    counts, and that they do not depend on the machine: tests/test_encoder_threads.py."""
    result = ingest(videos["bframes_mp4"], tmp_path)
    first = next(m.data for _, m in iter_video_messages(result.path))
    kind, count = transcode_threads(result.width - result.width % 2, result.height - result.height % 2)
    assert kind == "FRAME" and f" threads={count} ".encode() in first and b" sliced_threads=0 " in first


def test_a_video_is_ingested_without_opencv(videos, tmp_path):
    """OpenCV (15 MB of a 4K transcode's peak RSS) is for image folders only."""
    script = ("import sys; from pathlib import Path; from pipeline.ingest.stage import ingest_recording; "
              "ingest_recording(Path(sys.argv[1]), Path(sys.argv[2]), participant='P01', task='canonical'); "
              "print('cv2' in sys.modules)")
    argv = [sys.executable, "-c", script, str(videos["bframes_mp4"]), str(tmp_path / "a.mcap")]
    done = subprocess.run(argv, capture_output=True, text=True, check=True, timeout=120)
    assert done.stdout.split() == ["False"] and (tmp_path / "a.mcap").is_file()


def test_bframe_source_timestamps_are_presentation_order(videos, tmp_path):
    result = ingest(videos["bframes_mp4"], tmp_path, start_time_ns=START_NS)
    times = [t for t, _ in iter_video_messages(result.path)]
    with av.open(str(videos["bframes_mp4"])) as container:
        stream = container.streams.video[0]
        pts = sorted(p.pts for p in container.demux(stream) if p.size)
        time_base = stream.time_base
    want = [START_NS + round((p - pts[0]) * time_base * 10**9) for p in pts]
    assert times == want


def test_images_sorted_numerically_at_given_rate(videos, tmp_path):
    result = ingest(videos["images"], tmp_path, image_fps=10.0)
    messages = list(iter_video_messages(result.path))
    assert [t for t, _ in messages] == [i * 100_000_000 for i in range(24)]
    frames = decode_h264([m.data for _, m in messages])
    refs = [pattern(i, noise=0).astype(np.int16) for i in range(24)]
    for index, frame in enumerate(frames):
        rgb = frame.to_ndarray(format="rgb24").astype(np.int16)
        errors = [np.abs(rgb - ref).mean() for ref in refs]
        assert int(np.argmin(errors)) == index  # frame_10 is not right after frame_1


# --------------------------------------------------------------------------- calibration, metadata


def test_calibration_written_only_with_intrinsics(videos, tmp_path):
    intrinsics = Intrinsics(fx=400.0, fy=410.0, cx=160.0, cy=120.0,
                            distortion=(0.1, -0.05, 0.0, 0.0, 0.01))
    with_cal = ingest_recording(videos["h264_mp4"], tmp_path / "a.mcap", participant="P",
                                task="T", intrinsics=intrinsics, start_time_ns=START_NS)
    without = ingest_recording(videos["h264_mp4"], tmp_path / "b.mcap", participant="P",
                               task="T")
    cal = list(iter_decoded_messages(with_cal.path, "/overhead/calibration"))
    assert len(cal) == 1
    log_time, msg = cal[0]
    assert log_time == START_NS and msg.frame_id == "overhead"
    assert (msg.width, msg.height) == (320, 240)
    assert list(msg.K) == [400.0, 0.0, 160.0, 0.0, 410.0, 120.0, 0.0, 0.0, 1.0]
    assert list(msg.D) == pytest.approx([0.1, -0.05, 0.0, 0.0, 0.01])
    assert msg.distortion_model == "plumb_bob" and len(msg.P) == 12
    with open(without.path, "rb") as handle:
        topics = {c.topic for c in make_reader(handle).get_summary().channels.values()}
    assert topics == {"/overhead/video"}


def test_metadata_record(videos, tmp_path):
    source = videos["h265_mkv"]
    result = ingest(source, tmp_path)
    meta = read_recording_metadata(result.path)
    assert meta["participant"] == "P07" and meta["task"] == "gearbox"
    assert meta["source_file"] == "h265.mkv"
    assert meta["source_bytes"] == str(source.stat().st_size)
    assert meta["source_sha256"] == sha256_file(source)
    assert meta["source_codec"] == "hevc" and meta["codec"] == "h265"
    assert (meta["width"], meta["height"], meta["frames"]) == ("320", "240", "48")
    assert float(meta["duration_s"]) == pytest.approx(1.6, abs=0.002)
    assert meta["transcoded"] == "false" and meta["salvaged"] == "false"
    assert meta["pipeline_version"] == __version__


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("name,where", [("truncated_mp4", "frame"), ("truncated_mkv", "frame"),
                                        ("truncated_no_index_mp4", "container"),
                                        ("garbage", "container"), ("mpeg4_avi", "stream 0")])
def test_bad_video_raises_input_error_and_leaves_nothing(videos, tmp_path, name, where):
    with pytest.raises(InputError) as info:
        ingest(videos[name], tmp_path)
    assert info.value.file == str(videos[name])
    assert info.value.where.startswith(where) and info.value.message
    assert list(tmp_path.iterdir()) == []  # neither the target nor a temp file


def test_missing_file_and_empty_folder(tmp_path):
    with pytest.raises(InputError, match="not found"):
        ingest(tmp_path / "nope.mp4", tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no images"):
        ingest(tmp_path / "empty", tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]


@pytest.mark.parametrize("name", ["truncated_mp4", "truncated_mkv"])
def test_salvage_keeps_readable_prefix(videos, tmp_path, name):
    full = annexb_source_packets(videos["fast_mp4"] if "mp4" in name else videos["h264_mkv"])
    result = ingest(videos[name], tmp_path, salvage=True)
    messages = [m.data for _, m in iter_video_messages(result.path)]
    assert 10 < result.frames == len(messages) < FRAMES
    assert messages == [data for _, data, _ in full[: len(messages)]]
    assert result.warnings and any("readable prefix" in w for w in result.warnings)
    assert read_recording_metadata(result.path)["salvaged"] == "true"


def test_salvage_cannot_rescue_garbage(videos, tmp_path):
    with pytest.raises(InputError):
        ingest(videos["garbage"], tmp_path, salvage=True)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- Rerun


def assert_check_clean(output: str, topics: set[str]) -> None:
    """`rerun mcap check` exits 0 even with problems; its table says PROBLEM per topic."""
    rows = [line.split() for line in output.splitlines()
            if line.split() and line.split()[0] in ("ok", "PROBLEM")]
    assert {row[3] for row in rows} == topics, output
    assert all(row[0] == "ok" and row[4] == "—" for row in rows), output
    lowered = output.lower()
    assert "problem" not in lowered and "error" not in lowered and "warn" not in lowered


@pytest.mark.parametrize("name", ["h264_mp4", "h265_mkv", "bframes_mp4", "vfr_mp4"])
def test_rerun_mcap_check_is_clean(videos, tmp_path, name):
    result = ingest(videos[name], tmp_path, start_time_ns=START_NS,
                    intrinsics=Intrinsics(300.0, 300.0, 160.0, 120.0))
    proc = run_rerun("mcap", "check", "--full", str(result.path))
    assert proc.returncode == 0, proc.stderr
    assert_check_clean(proc.stdout + proc.stderr, {"/overhead/video", "/overhead/calibration"})


def test_assert_check_clean_catches_problems():
    bad = ("Status   ID  Chunks  Topic  Issues\n"
           "PROBLEM   1       4  /overhead/video     3 unordered chunks on message_log_time\n")
    with pytest.raises(AssertionError):
        assert_check_clean(bad, {"/overhead/video"})


def rrd_video_samples(rrd: Path) -> list[tuple[int, bytes]]:
    """(timestamp ns, sample bytes) of every VideoStream row in the .rrd, by time."""
    from rerun.chunk import RrdReader

    samples = []
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path != "/overhead/video" or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if "VideoStream:sample" not in batch.schema.names:
            continue
        times = batch.column("message_log_time").cast("int64").to_pylist()
        for t, sample in zip(times, batch.column("VideoStream:sample").to_pylist(), strict=True):
            samples.append((t, bytes(sample[0])))
    return sorted(samples)


@pytest.mark.parametrize("name,frames", [("h264_mp4", FRAMES), ("bframes_mp4", 48)])
def test_rerun_convert_video_stream_decodes(videos, tmp_path, name, frames):
    result = ingest(videos[name], tmp_path, start_time_ns=START_NS)
    rrd = tmp_path / "out.rrd"
    proc = run_rerun("mcap", "convert", str(result.path), "-o", str(rrd),
                     "--application-id", "ingest_test")
    assert proc.returncode == 0 and rrd.stat().st_size > 0, proc.stderr
    assert " ERROR" not in proc.stderr and " WARN" not in proc.stderr, proc.stderr
    samples = rrd_video_samples(rrd)
    assert [t for t, _ in samples] == [t for t, _ in iter_video_messages(result.path)]
    assert len(decode_h264([s for _, s in samples])) == frames


def test_reordered_packets_found_mid_stream_fall_back_to_transcode(videos, tmp_path,
                                                                   monkeypatch):
    """Some muxers do not flag B-frames; PTS going backwards in decode order must catch it."""
    import pipeline.ingest.stage as ingest_module

    real_plan = ingest_module._plan_file

    def unflagged(source, container):
        plan = real_plan(source, container)
        plan.transcode_reason, plan.codec = None, "h264"  # pretend has_b_frames was 0
        return plan

    monkeypatch.setattr(ingest_module, "_plan_file", unflagged)
    result = ingest(videos["bframes_mp4"], tmp_path)
    assert result.transcoded and "reordered" in result.transcode_reason
    samples = [m.data for _, m in iter_video_messages(result.path)]
    assert no_reordering(samples) == (48, True)


def test_parameter_sets_prepended_to_idr_lacking_them(videos):
    """Annex B sources may carry SPS/PPS only once; later IDRs must get them prepended."""
    from pipeline.io.annexb import ParamSets

    packets = annexb_source_packets(videos["h264_avi"])
    idrs = [data for _, data, key in packets if key and 5 in nal_types(data, hevc=False)]
    bare = b"".join(b"\x00\x00\x01" + nal for t, nal in nal_units(idrs[1], "h264")
                    if t not in (7, 8))
    plain_i = next(data for _, data, key in packets if key and 5 not in nal_types(data, False))
    params = ParamSets("h264", None)
    assert params.ensure(idrs[0]) == idrs[0]          # already complete: untouched
    fixed = params.ensure(bare)
    assert fixed.endswith(bare) and {7, 8, 5} <= nal_types(fixed, hevc=False)
    assert len(decode_h264([fixed])) == 1             # decodable on its own
    assert params.ensure(plain_i) == plain_i          # a non-IDR I-slice is not a seek point
