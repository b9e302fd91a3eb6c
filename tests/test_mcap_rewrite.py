"""Adding channels to an ingested MCAP keeps every original record."""

from __future__ import annotations

import json

import pytest
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from mcap.reader import make_reader

from pipeline.ingest.stage import ingest_recording
from pipeline.io.mcap_rewrite import NewChannel, protobuf_channel, rewrite_mcap, topics
from pipeline.io.mcap_video import read_recording_metadata
from pipeline.model.errors import InputError
from tests.video_fixtures import write_video


def raw_messages(path, topic=None):
    with path.open("rb") as handle:
        return [(c.topic, m.log_time, m.data)
                for _, c, m in make_reader(handle).iter_messages(log_time_order=True)
                if topic is None or c.topic == topic]


@pytest.fixture()
def recording(tmp_path):
    source = write_video(tmp_path / "src.mp4", frames=30)
    out = tmp_path / "P01" / "canonical.mcap"
    ingest_recording(source, out, participant="P01", task="canonical")
    return out


def test_new_channels_merge_in_time_order(recording):
    video = raw_messages(recording, "/overhead/video")
    times = [t for _, t, _ in video]
    payload = [(t, json.dumps({"i": i}).encode()) for i, t in enumerate(times[::3])]
    extra = NewChannel("/test/json", "test", "jsonschema", b"{}", "json", payload)
    notes = protobuf_channel("/test/annotations", ImageAnnotations,
                             [(times[1], ImageAnnotations())])
    rewrite_mcap(recording, [extra, notes], metadata={"stage": {"k": "v"}})
    after = raw_messages(recording)
    assert [m for m in after if m[0] == "/overhead/video"] == video
    assert [(t, d) for topic, t, d in after if topic == "/test/json"] == payload
    assert [t for _, t, _ in after] == sorted(t for _, t, _ in after)
    assert topics(recording) == {"/overhead/video", "/test/json", "/test/annotations"}
    assert read_recording_metadata(recording)["participant"] == "P01"
    assert read_recording_metadata(recording, "stage") == {"k": "v"}
    # running the stage again replaces its channel instead of adding a second one
    rewrite_mcap(recording, [NewChannel("/test/json", "test", "jsonschema", b"{}", "json", [])])
    assert not raw_messages(recording, "/test/json")
    assert "/test/annotations" in topics(recording)


def test_corrupt_mcap_is_an_input_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 50)
    with pytest.raises(InputError, match="not a readable MCAP"):
        rewrite_mcap(bad, [])
    assert bad.read_bytes().startswith(b"\x89MCAP")
    assert [p.name for p in tmp_path.iterdir()] == ["bad.mcap"]
