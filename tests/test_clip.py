"""One video per session: a recording names a span of a video (`clip`);
ingest keeps only that span, cut at packets by PTS, the first GOP re-encoded when the in-point
is not a keyframe; video_time 0 is the in-point and the MCAP's timestamps stay
start_time + time in the video."""

from __future__ import annotations

import shutil
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pytest

from pipeline.ingest.stage import ingest_recording
from pipeline.io.annexb import is_keyframe
from pipeline.io.mcap_video import iter_video_messages, read_recording_metadata
from pipeline.jobs.keys import mcap_provenance
from pipeline.jobs.session import detect_session, ingest_session, segment_session
from pipeline.model.errors import InputError
from pipeline.model.session import clip_seconds, load_session
from tests.video_fixtures import annexb_source_packets, decode_h264, pattern, write_image_folder, write_video

NS = 1_000_000_000
START = 1_769_868_300 * NS  # 2026-01-31T14:05:00Z


@pytest.mark.parametrize("text,seconds", [(70.5, 70.5), (3, 3.0), ("00:01:10.5", 70.5), ("01:10.5", 70.5),
                                          ("00:02:05", 125.0), ("125", 125.0), ("1:00:00", 3600.0)])
def test_clip_times(text, seconds):
    assert clip_seconds(text, Path("session.toml"), "recordings.actual.clip[0]") == seconds


@pytest.mark.parametrize("clip,where,message", [
    ('["00:02:05", "00:01:10.5"]', "recordings.actual.clip", "must come after the in-point"),
    ('["1:10.5", "2 minutes"]', "recordings.actual.clip[1]", "expected seconds or a time"),
    ('["00:01:75", 130]', "recordings.actual.clip[0]", "seconds must be below 60"),
    ("[-3, 10]", "recordings.actual.clip[0]", "at or after the video's start"),
])
def test_bad_clips_name_the_key(study, tmp_path, clip, where, message):
    write_video(tmp_path / "session.mp4", frames=4)
    (tmp_path / "session.toml").write_text('participant = "P01"\n[recordings.actual]\n'
                                           f'video = "session.mp4"\nclip = {clip}\n')
    with pytest.raises(InputError) as info:
        load_session(tmp_path, study)
    assert info.value.where == where and message in info.value.message


def test_a_clip_needs_a_video(study, tmp_path):
    (tmp_path / "a.csv").write_text("step,action\n")
    (tmp_path / "session.toml").write_text('participant = "P01"\n[recordings.actual]\n'
                                           'demonstration = "a.csv"\nclip = [0, 10]\n')
    with pytest.raises(InputError, match="a clip needs a `video`"):
        load_session(tmp_path, study)


# --------------------------------------------------------------------------- cutting one video


@pytest.fixture(scope="module")
def gop_videos(tmp_path_factory) -> dict[str, Path]:
    """150 frames at 30 frames/s, a keyframe every 30 frames exactly (no scene cuts)."""
    folder = tmp_path_factory.mktemp("clips")
    return {"h264": write_video(folder / "v.mp4", frames=150, options={"x264-params": "scenecut=0"}),
            "h265": write_video(folder / "v.mkv", codec="libx265", frames=150)}


@pytest.mark.parametrize("codec", ["h264", "h265"])
def test_in_point_inside_a_gop_reencodes_up_to_the_next_keyframe(gop_videos, tmp_path, codec):
    source = gop_videos[codec]
    result = ingest_recording(source, tmp_path / "c.mcap", participant="P01", task="actual", clip=(1.5, 3.9),
                              start_time_ns=START)
    reference = annexb_source_packets(source)
    messages = list(iter_video_messages(result.path))
    kept = list(range(45, 117))  # frames at 1.500 s .. 3.867 s; 3.900 s is the out-point, excluded
    assert result.frames == len(messages) == len(kept) and not result.transcoded
    assert [t for t, _ in messages] == [START + reference[i][0] for i in kept]
    samples = [m.data for _, m in messages]
    # the re-encoded head (45..59) starts on a keyframe; from the source's keyframe at 60 on,
    # the bytes are the source's
    assert is_keyframe(samples[0], codec) and not any(is_keyframe(s, codec) for s in samples[1:15])
    assert samples[15:] == [reference[i][1] for i in kept[15:]]
    decoded = decode_h264(samples, "h264" if codec == "h264" else "hevc")
    assert len(decoded) == len(kept)
    for k in range(15):  # the head looks like the source frames it replaces
        rgb = decoded[k].to_ndarray(format="rgb24").astype(np.int16)
        assert np.abs(rgb - pattern(45 + k).astype(np.int16)).mean() < 16
    meta = read_recording_metadata(result.path)
    assert meta["clip_s"] == "[1.500000, 3.900000]" and meta["clip_first_frame_s"] == "1.500000"
    assert meta["clip_head_transcoded"] == "15" and meta["t0_ns"] == str(START + 1_500_000_000)
    assert meta["frames"] == "72" and float(meta["duration_s"]) == pytest.approx(2.4)


def test_in_point_on_a_keyframe_is_a_plain_remux(gop_videos, tmp_path):
    result = ingest_recording(gop_videos["h264"], tmp_path / "c.mcap", participant="P01", task="actual",
                              clip=(2.0, 4.0))
    reference = annexb_source_packets(gop_videos["h264"])
    assert [m.data for _, m in iter_video_messages(result.path)] == [reference[i][1] for i in range(60, 120)]
    assert read_recording_metadata(result.path)["clip_head_transcoded"] == "0"


def test_in_point_between_frames_starts_at_the_next_frame(gop_videos, tmp_path):
    result = ingest_recording(gop_videos["h264"], tmp_path / "c.mcap", participant="P01", task="actual",
                              clip=(1.51, 2.0))
    times = [t for t, _ in iter_video_messages(result.path)]
    assert times[0] == round(46 * NS / 30) and len(times) == 14


def test_clip_of_a_transcoded_source_and_of_an_image_folder(tmp_path):
    bframes = write_video(tmp_path / "b.mp4", frames=60, bframes=3)
    result = ingest_recording(bframes, tmp_path / "b.mcap", participant="P01", task="actual", clip=(0.5, 1.5))
    assert result.transcoded and result.frames == 30
    assert [t for t, _ in iter_video_messages(result.path)][0] == 500_000_000
    images = write_image_folder(tmp_path / "images", frames=24)
    result = ingest_recording(images, tmp_path / "i.mcap", participant="P01", task="actual", image_fps=10.0,
                              clip=(1.0, 2.0))
    assert [t for t, _ in iter_video_messages(result.path)] == [k * 100_000_000 for k in range(10, 20)]


@pytest.mark.parametrize("clip,message", [((6.0, 7.0), "starts at 6.000 s, after the end of the video"),
                                          ((1.0, 9.0), "ends at 9.000 s, after the end of the video")])
def test_clip_outside_the_video(gop_videos, tmp_path, clip, message):
    with pytest.raises(InputError) as info:
        ingest_recording(gop_videos["h264"], tmp_path / "c.mcap", participant="P01", task="actual", clip=clip)
    assert info.value.where == "clip" and message in info.value.message
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- a session in one video


def concatenate(parts: list[Path], target: Path) -> list[Fraction]:
    """The parts' packets one after the other in one mp4, not re-encoded; each part's start (s)."""
    with av.open(str(parts[0])) as first:
        template = first.streams.video[0]
        extradata, time_base = template.codec_context.extradata, template.time_base
        with av.open(str(target), "w", format="mp4") as out:
            stream = out.add_stream_from_template(template)
            offset, starts = 0, []
            for part in parts:
                with av.open(str(part)) as container:
                    source = container.streams.video[0]
                    assert source.codec_context.extradata == extradata and source.time_base == time_base
                    starts.append(offset * time_base)
                    end = 0
                    for packet in container.demux(source):
                        if packet.dts is None:
                            continue
                        end = max(end, packet.pts + packet.duration)
                        packet.pts, packet.dts = packet.pts + offset, packet.dts + offset
                        packet.stream = stream
                        out.mux(packet)
                    offset += end
    return starts


def run_video_stages(study, folder: Path, out: Path) -> None:
    session = load_session(folder, study)
    for outcome in [*ingest_session(session, out), *detect_session(study, session, out, workers=1),
                    *segment_session(study, session, out)]:
        assert outcome.status == "written", outcome


@pytest.fixture(scope="module")
def one_video_and_separate(study, simulated_session, tmp_path_factory):
    """The simulated session run from its two videos, and from one video holding both."""
    root = tmp_path_factory.mktemp("onevideo")
    separate, joined = root / "separate" / "P03", root / "joined" / "P03"
    separate.mkdir(parents=True)
    joined.mkdir(parents=True)
    for name in ("canonical.mp4", "actual.mp4"):
        shutil.copy(simulated_session / name, separate / name)
    (separate / "session.toml").write_text('participant = "P03"\n[recordings.canonical]\n'  # log times
                                           'video = "canonical.mp4"\nstart_time = 1970-01-01T00:00:00Z\n'
                                           '[recordings.actual]\nvideo = "actual.mp4"\n'  # = video times
                                           'start_time = 1970-01-01T00:00:00Z\n')
    starts = concatenate([separate / "canonical.mp4", separate / "actual.mp4"], joined / "session.mp4")
    with av.open(str(joined / "session.mp4")) as container:
        stream = container.streams.video[0]
        end = float(stream.duration * stream.time_base)
    split = float(starts[1])
    assert split == pytest.approx(43.9) and end == pytest.approx(155.0)
    # seconds for one clip, clock times for the other
    (joined / "session.toml").write_text(
        'participant = "P03"\n'
        f'[recordings.canonical]\nvideo = "session.mp4"\nclip = [0, {split}]\n'
        'start_time = "2026-01-31T14:05:00Z"\n'
        '[recordings.actual]\nvideo = "session.mp4"\nclip = ["00:00:43.9", "00:02:35"]\n'
        'start_time = "2026-01-31T14:05:00Z"\n')
    run_video_stages(study, separate, root / "separate" / "out")
    run_video_stages(study, joined, root / "joined" / "out")
    return root / "separate" / "out" / "P03", root / "joined" / "out" / "P03", split, joined


@pytest.mark.parametrize("task", ["canonical", "actual"])
def test_one_video_gives_the_separate_files_results(one_video_and_separate, task):
    separate, joined, split, _ = one_video_and_separate
    offset = START + (round(split * NS) if task == "actual" else 0)
    ours = list(iter_video_messages(joined / f"{task}.mcap"))
    theirs = list(iter_video_messages(separate / f"{task}.mcap"))
    assert [m.data for _, m in ours] == [m.data for _, m in theirs]
    assert [t for t, _ in ours] == [offset + t for t, _ in theirs]  # start_time + in-point + t
    meta = read_recording_metadata(joined / f"{task}.mcap")
    assert meta["t0_ns"] == str(offset) and meta["clip_head_transcoded"] == "0"
    detections = pd.read_parquet(joined / f"{task}.detections.parquet")
    reference = pd.read_parquet(separate / f"{task}.detections.parquet")
    logged = ["t_ns", "time"]  # the log times: the clip's start further on, the rest the same
    pd.testing.assert_frame_equal(detections.drop(columns=logged), reference.drop(columns=logged))
    assert (detections.t_ns - reference.t_ns == offset).all()
    assert (detections.time - reference.time == pd.Timedelta(offset, unit="ns")).all()
    actions = pd.read_parquet(joined / f"{task}.actions.parquet")
    alone = pd.read_parquet(separate / f"{task}.actions.parquet")
    utc = ["start_time", "end_time"]
    pd.testing.assert_frame_equal(actions.drop(columns=utc), alone.drop(columns=utc))
    assert (actions[utc] - alone[utc] == pd.Timedelta(offset, unit="ns")).all().all()
    assert len(actions) == {"canonical": 6, "actual": 17}[task]


def test_both_clips_share_the_source_digest_and_key_on_their_clip(study, one_video_and_separate, tmp_path):
    _, joined_out, _, joined = one_video_and_separate
    folder, out = tmp_path / "P03", tmp_path / "out"
    shutil.copytree(joined, folder)
    shutil.copytree(joined_out, out / "P03")
    digests = {task: mcap_provenance(out / "P03" / f"{task}.mcap")["inputs"]["video"]["sha256"]
               for task in ("canonical", "actual")}
    assert digests["canonical"] == digests["actual"]
    manifest = folder / "session.toml"
    manifest.write_text(manifest.read_text().replace('"00:02:35"', '"00:02:30"'))
    session = load_session(folder, study)
    assert {o.task: o.status for o in ingest_session(session, out)} == {"canonical": "up to date",
                                                                       "actual": "written"}
    assert read_recording_metadata(out / "P03" / "actual.mcap")["clip_s"] == "[43.900000, 150.000000]"
