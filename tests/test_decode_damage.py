"""Damage that only decoding reveals: detect counts and reports the
undecodable and concealed frames and goes on, one image per frame, times aligned."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.io.mcap_video import iter_video_messages


@pytest.fixture(scope="module")
def garbled(tagged_clip, tmp_path_factory) -> tuple[Path, int, int]:
    """A composed clip whose MCAP has one frame of pure garbage (undecodable) and one whose
    slice data ends in garbage (the decoder conceals it): (mcap, undecodable, concealed)."""
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo

    from pipeline.ingest import ingest_recording
    from pipeline.io.layout import VIDEO_TOPIC
    from pipeline.io.mcap_rewrite import protobuf_channel, rewrite_mcap

    path = tmp_path_factory.mktemp("garbled") / "canonical.mcap"
    ingest_recording(tagged_clip, path, participant="P01", task="canonical")
    rng = np.random.default_rng(5)
    bad, concealed = 47, 20

    def messages():
        for index, (t_ns, message) in enumerate(iter_video_messages(path)):
            data = message.data
            if index == bad:
                data = b"\x00\x00\x00\x01" + rng.bytes(len(data))
            elif index == concealed:
                data = data[:len(data) // 3] + rng.bytes(len(data) - len(data) // 3)
            yield t_ns, CompressedVideo(timestamp=message.timestamp, frame_id=message.frame_id,
                                        data=data, format=message.format)

    rewrite_mcap(path, add=[protobuf_channel(VIDEO_TOPIC, CompressedVideo, list(messages()))])
    return path, bad, concealed


@pytest.mark.parametrize("start,stop", [(0, None), (40, 60), (47, 48), (10, 30)])
def test_decode_range_counts_damage_and_keeps_every_frame(garbled, start, stop):
    from pipeline.detect.video import DecodeDamage, decode_range

    path, bad, concealed = garbled
    times = [t for t, _ in iter_video_messages(path)]
    damage = DecodeDamage()
    decoded = [(index, t_ns, gray.copy())
               for index, t_ns, gray in decode_range(path, start, stop, damage=damage)]
    wanted = list(range(start, stop if stop is not None else len(times)))
    assert [index for index, _, _ in decoded] == wanted
    assert [t for _, t, _ in decoded] == [times[i] for i in wanted]
    assert {gray.shape for _, _, gray in decoded} == {(640, 960)}
    assert damage.undecodable == ([bad] if bad in wanted else [])
    assert damage.concealed == ([concealed] if concealed in wanted else [])
    for index, _, gray in decoded:
        assert (gray.min() == gray.max() == 128) == (index == bad)  # a flat stand-in for that frame only


@pytest.mark.parametrize("workers", [1, 2])
def test_detect_reports_damaged_frames_and_goes_on(garbled, study, workers):
    from pipeline.detect import detect_recording

    path, bad, concealed = garbled
    result = detect_recording(path, study, task="canonical", participant="P01", workers=workers)
    assert result.quality["video_damage"] == {"undecodable_frames": 1, "concealed_frames": 1,
                                              "undecodable": [bad], "concealed": [concealed]}
    frames = set(result.detections.frame)
    assert bad not in frames and {bad - 1, bad + 1} <= frames
    times = [t for t, _ in iter_video_messages(path)]
    assert list(result.frame_times_ns) == times
    by_frame = result.detections.groupby("frame").t_ns.first()
    assert all(by_frame[f] == times[f] for f in by_frame.index)
