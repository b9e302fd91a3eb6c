"""The detect stage on composed and rendered clips: rejections, fast path, outputs, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import tomli_w
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from pipeline.detect.chunks import plan_chunks
from pipeline.detect.stage import (
    ANNOTATIONS_TOPIC,
    DETECTIONS_TOPIC,
    DetectorConfig,
    DetectResult,
    detect_recording,
    teleports,
    write_detections,
)
from pipeline.detect.video import decode_range
from pipeline.io.tables import read_provenance, table_schema
from pipeline.model.errors import InputError
from pipeline.model.rig import Rig
from pipeline.model.schemas import schema_dir
from pipeline.model.study import Study, load_study
from tests.builders import (
    CAMERA,
    _canonical_layout,
    compose_clip,
)
from tests.helpers import base_document


@pytest.fixture(scope="module")
def composed(rig: Rig, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return compose_clip(tmp_path_factory.mktemp("detect") / "canonical.mcap", rig,
                        _canonical_layout, 90)


@pytest.fixture(scope="module")
def composed_result(composed: Path, study: Study, rig: Rig) -> DetectResult:
    return detect_recording(composed, study, task="canonical", participant="P01", config=DetectorConfig(),
                            workers=1)


def test_config_from_study_toml(tmp_path: Path) -> None:
    """Every [detector] key reaches the config: values that differ from every default (but
    `threads`, whose one accepted value is its default: tests/test_input_validation.py)."""
    document = base_document()
    changed = {"quad_decimate": 1.5, "quad_sigma": 0.8, "refine_edges": False, "decode_sharpening": 0.5,
               "full_frame_every": 12, "min_full_gap": 3, "lost_full_every": 4,
               "roi_scale": 2.0, "roi_margin_px": 20.0, "max_motion_px": 90.0, "mosaic_width": 800,
               "reuse_max_diff": 0.0, "min_decision_margin": 40.0, "max_hamming": 0,
               "max_speed_cm_s": 150.0, "max_teleport_frames": 5, "inlier_px": 2.5, "bump_px": 9.0,
               "bump_min_frames": 20, "bump_min_tags": 3, "chunk_s": 4.5,
               "scale_with_resolution": False}
    defaults = DetectorConfig()
    assert set(changed) | {"threads"} == set(defaults.as_dict())
    assert all(getattr(defaults, key) != value for key, value in changed.items())
    document["detector"] = changed
    path = tmp_path / "study.toml"
    path.write_text(tomli_w.dumps(document))
    assert load_study(path).detector == DetectorConfig(**changed)
    del document["detector"]
    path.write_text(tomli_w.dumps(document))
    assert load_study(path).detector == defaults


def test_positions_and_rejections_on_a_composed_clip(composed_result: DetectResult) -> None:
    df = composed_result.detections
    assert composed_result.quality["frames"] == 90
    ok = df[df["accepted"]]
    for tag, (x, y) in {10: (66.0, 36.0), 11: (96.0, 46.0), 13: (15.0, 40.0)}.items():
        rows = ok[ok["tag_id"] == tag]
        assert len(rows) >= 85
        assert abs(rows["table_x_cm"] - x).max() < 0.5 and abs(rows["table_y_cm"] - y).max() < 0.5
    false_id = df[df["tag_id"] == 99]
    assert len(false_id) and (false_id["reject_reason"] == "unknown_id").all()
    jumped = df[(df["tag_id"] == 13) & df["frame"].isin([40, 41])]
    # the fast path may only see the jump at the full pass it triggers (frame 41)
    assert 1 <= len(jumped) <= 2 and (jumped["reject_reason"] == "teleport").all()
    quality = composed_result.quality
    assert quality["rejected"]["teleport"] == len(jumped)
    assert quality["rejected"]["unknown_id"] == len(false_id)
    assert quality["visibility"]["10"] > 0.95
    assert len(composed_result.homographies) == 1 and not composed_result.homographies[0].bumped


def test_a_chunk_decodes_from_the_previous_keyframe(composed: Path) -> None:
    whole = {i: (t, img.copy()) for i, t, img in decode_range(composed)}
    assert sorted(whole) == list(range(90))
    part = {i: (t, img.copy()) for i, t, img in decode_range(composed, 45, 62)}  # keyframes 30, 60
    assert sorted(part) == list(range(45, 62))
    for i, (t, img) in part.items():
        assert t == whole[i][0] and np.array_equal(img, whole[i][1])


def test_teleport_filter_keeps_fast_real_motion() -> None:
    t = np.arange(30) / 30.0
    moving = np.column_stack([100.0 * t, np.zeros(30)])  # 1 m/s: a hand carrying a part
    assert not teleports(t, moving, 300.0, max_frames=3).any()
    spike = moving.copy()
    spike[10] += [60.0, 0.0]
    assert teleports(t, spike, 300.0, max_frames=3).tolist() == [i == 10 for i in range(30)]
    moved = np.where(t[:, None] < 0.5, 0.0, 50.0) * np.array([1.0, 0.0])  # put down elsewhere
    assert not teleports(t, moved, 300.0, max_frames=3)[16:].any()


def test_bumped_camera_end_to_end(rig: Rig, study: Study, tmp_path: Path) -> None:
    shifted = np.array([[1.0, 0.0, 14.0], [0.0, 1.0, -10.0], [0.0, 0.0, 1.0]]) @ CAMERA
    path = compose_clip(tmp_path / "bump.mcap", rig, lambda f: {10: (66.0, 36.0)}, 60,
                        camera=lambda f: CAMERA if f < 30 else shifted)
    result = detect_recording(path, study, task="canonical", participant="P01", config=DetectorConfig(),
                              workers=1)
    assert [(s.start_frame, s.bumped) for s in result.homographies] == [(0, False), (30, True)]
    rows = result.detections[result.detections["tag_id"] == 10]
    assert abs(rows["table_x_cm"] - 66.0).max() < 0.5  # both sides of the bump
    assert result.quality["homography"]["bumps"] == 1


def test_outputs_parquet_and_mcap_channels(composed: Path, composed_result: DetectResult,
                                           tmp_path: Path) -> None:
    mcap = tmp_path / "copy.mcap"
    mcap.write_bytes(composed.read_bytes())
    parquet = tmp_path / "detections.parquet"
    write_detections(mcap, composed_result, parquet, provenance={"stage": "detect"})
    assert pq.read_schema(parquet).remove_metadata().equals(table_schema("detections").remove_metadata())
    back = pd.read_parquet(parquet)
    assert len(back) == len(composed_result.detections)
    assert read_provenance(parquet) == {"stage": "detect"}

    schema = json.loads((schema_dir() / "mcap" / "tag_detections.schema.json").read_text())
    validator = jsonschema.Draft202012Validator(schema)
    counts: dict[str, int] = {}
    df = composed_result.detections
    jumps = set(df.loc[df["reject_reason"] == "teleport", "frame"])
    with mcap.open("rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        for _s, channel, message in reader.iter_messages(topics=[DETECTIONS_TOPIC]):
            payload = json.loads(message.data)
            validator.validate(payload)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if payload["frame"] in jumps:
                reasons = {d["id"]: d["reject_reason"] for d in payload["detections"]}
                assert reasons[13] == "teleport" and reasons[10] is None
        for _s, channel, message, decoded in reader.iter_decoded_messages(topics=[ANNOTATIONS_TOPIC]):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            assert len(decoded.points) == len(decoded.texts)
            assert all(len(p.points) == 4 for p in decoded.points)
            assert message.log_time == decoded.points[0].timestamp.ToNanoseconds()
        topics = {c.topic for c in reader.get_summary().channels.values()}
    assert {"/overhead/video", DETECTIONS_TOPIC, ANNOTATIONS_TOPIC} <= topics
    assert counts == {DETECTIONS_TOPIC: 90, ANNOTATIONS_TOPIC: 90}


def test_no_video_channel(study: Study, rig: Rig, tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    with path.open("wb") as handle:
        writer = Writer(handle)
        writer.start()
        channel = writer.register_channel("/other", "json", writer.register_schema("x", "jsonschema", b"{}"))
        writer.add_message(channel, 0, b"{}", 0)
        writer.finish()
    with pytest.raises(InputError, match="no /overhead/video channel; run `pipeline ingest` first"):
        detect_recording(path, study, task="canonical", participant="P01", config=DetectorConfig())


def test_no_corner_tags(study: Study, rig: Rig, tmp_path: Path) -> None:
    path = compose_clip(tmp_path / "nocorners.mcap", rig, lambda f: {10: (66.0, 36.0)}, 12,
                        corners=False)
    with pytest.raises(InputError, match=r"no corner tags 0-3 seen in 12 frames: cannot compute"):
        detect_recording(path, study, task="canonical", participant="P01", config=DetectorConfig(), workers=1)


def test_none_of_the_task_tags(study: Study, rig: Rig, tmp_path: Path) -> None:
    path = compose_clip(tmp_path / "other.mcap", rig, lambda f: {20: (68.0, 36.0)}, 12)
    with pytest.raises(InputError, match=r"none of task 'canonical' tags .* seen in 12 frames"):
        detect_recording(path, study, task="canonical", participant="P01", config=DetectorConfig(), workers=1)


# ------------------------------------------------------------------ rendered video


@pytest.fixture(scope="module")
def rendered(rendered_canonical: Path) -> Path:
    return rendered_canonical


def test_rendered_fixed_objects_and_fast_path_agreement(rendered: Path, study: Study, rig: Rig) -> None:
    calls: list[tuple[int, int | None]] = []
    fast = detect_recording(rendered, study, task="canonical", participant="P02", config=DetectorConfig(),
                            workers=2,
                            progress=lambda done, total: calls.append((done, total)))
    frames = fast.quality["frames"]
    assert calls[-1] == (frames, frames) and [c[0] for c in calls] == sorted(c[0] for c in calls)
    plan = plan_chunks(rendered, chunk_s=DetectorConfig().chunk_s)
    assert fast.quality["search"]["chunks"] == len(plan) > 1
    full = detect_recording(rendered, study, task="canonical", participant="P02",
                            config=DetectorConfig(full_frame_every=1), workers=1)
    assert fast.quality["search"]["roi_passes"] > fast.quality["search"]["full_frame_passes"]
    assert full.quality["search"]["roi_passes"] == 0
    ok = fast.detections[fast.detections["accepted"]]
    for obj in rig.tasks["canonical"].fixed:
        rows = ok[ok["tag_id"] == obj.id]
        assert len(rows) > 0.5 * frames
        x, y = rows["table_x_cm"].median(), rows["table_y_cm"].median()
        assert np.hypot(x - obj.position[0], y - obj.position[1]) < 1.0
    # resting tags (the full-frame detector sees them within 0.3 px of their previous frame)
    keys = ["frame", "tag_id"]
    a = full.detections[full.detections["accepted"]].sort_values(keys)
    prev = a.groupby("tag_id")[["cx", "cy"]].shift(1)
    resting = a[np.hypot(a["cx"] - prev["cx"], a["cy"] - prev["cy"]) < 0.3]
    both = resting.merge(ok, on=keys, suffixes=("_full", "_fast"))
    assert len(both) >= 0.97 * len(resting)
    corner_diff = np.abs(np.stack(both["corners_full"]) - np.stack(both["corners_fast"]))
    assert np.percentile(corner_diff, 99) < 0.3 and corner_diff.max() < 1.0
