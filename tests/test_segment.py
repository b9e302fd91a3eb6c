"""The segment stage on hand-scripted detection tables: events, timing, outputs.

The scene builders (`Script`, `canonical_script`) live in tests/builders.py; they are
imported here too because other test modules import them from this one.
"""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from pipeline.ingest.stage import ingest_recording
from pipeline.io.tables import read_provenance, table_schema
from pipeline.model.errors import InputError
from pipeline.model.schemas import schema_dir
from pipeline.segment.stage import (
    SEGMENTS_TOPIC,
    build_tracks,
    detect_events,
    segment_recording,
    write_segmentation,
)
from pipeline.segment.tracks import build_timeline
from tests.builders import (  # noqa: F401 - re-exported: other test modules import them from here
    BOXES,
    CORNERS,
    DEST,
    FPS,
    HOME,
    PLACE,
    T0_NS,
    TOOL,
    Script,
    Truth,
    canonical_script,
    plan_detections,
)
from tests.video_fixtures import write_video

# --------------------------------------------------------------------------- helpers

FRAME = 1.0 / FPS


def events_of(detections: pd.DataFrame, rig, task: str = "canonical"):
    timeline = build_timeline(detections["frame"].to_numpy(), detections["t_ns"].to_numpy())
    tracks = build_tracks(detections, timeline, rig.tasks[task].tag_ids, rig)
    return detect_events(tracks, timeline, rig, task_key=task)


def segment(detections, study, rig, task="canonical", **kwargs):
    return segment_recording(detections, study, task=task, participant="P01", **kwargs)


# --------------------------------------------------------------------------- events


def test_canonical_session_with_hidden_carries(study, rig):
    script, truth = canonical_script()
    seg = segment(script.detections(noise_cm=0.15, seed=3), study, rig)
    actions = seg.actions
    assert list(actions["action_id"]) == [s.action for s in truth]
    assert not actions["corrected"].any()
    assert (actions["confidence"] > 0.9).all()
    for row, true in zip(actions.itertuples(), truth, strict=True):
        if true.action in PLACE:
            # the hand hides the part from 0.2 s before the carry to 0.3 s after it: the span
            # is bounded by the last and first sightings
            assert true.t_start - 0.2 - 2 * FRAME <= row.t_start <= true.t_start
            assert true.t_end <= row.t_end <= true.t_end + 0.3 + 2 * FRAME
            # ... and so is each time's interval: 1.5 s unseen, so either may be > 0.5 s off
            assert row.t_start_lo <= true.t_start <= row.t_start_hi
            assert row.t_end_lo <= true.t_end <= row.t_end_hi
            assert row.t_start_hi - row.t_start_lo > 1.0 and list(row.flags) == ["uncertain_time"]
            assert row.evidence_tags == [PLACE[true.action], 10 if true.action in (0, 5) else 11]
        else:
            # the span is the time within 5 cm of the target: a little before/after the stop
            assert abs(row.t_start - true.t_start) < 0.15 and abs(row.t_end - true.t_end) < 0.15
            assert row.evidence_tags == [16, TOOL[true.action]]
            # the tool is in view throughout: its dwell's edges are known to a frame
            assert row.t_start_hi - row.t_start_lo <= FRAME + 1e-9 and list(row.flags) == []
            assert row.t_end_hi - row.t_end_lo <= FRAME + 1e-9
        assert row.frame_start == round(row.t_start * FPS) and row.frame_end == round(row.t_end * FPS)
    assert seg.t0_ns == T0_NS


def test_carry_hidden_mid_way_keeps_exact_span(study, rig):
    script = Script(duration=8.0)
    for tag, xy in {**HOME, **BOXES}.items():
        script.rest(tag, xy)
    script.move(12, 2.0, 3.2, DEST[12]).hide(12, 2.3, 2.9)  # visible when it leaves and lands
    (event,) = events_of(script.detections(), rig)
    assert event.action == 0 and event.tags == (12, 10)
    assert abs(event.t_start - 2.0) <= FRAME and abs(event.t_end - 3.2) <= FRAME
    assert event.detail["coverage"] == 1.0


def test_t_end_is_the_start_of_the_long_stillness(study, rig):
    """A 0.6 s pause near the anchor is not the end; the >= 1 s stillness after it is."""
    script = Script(duration=9.0)
    for tag, xy in {**HOME, **BOXES}.items():
        script.rest(tag, xy)
    script.move(12, 2.0, 3.0, (72.0, 30.0))          # a first stop, within 20 cm of box 10
    script.move(12, 3.6, 4.1, DEST[12])               # ... moved on after 0.6 s
    for noise in (0.0, 0.1):
        (event,) = events_of(script.detections(noise_cm=noise, seed=1), rig)
        assert abs(event.t_end - 4.1) <= FRAME + 1e-9, noise
        assert abs(event.t_start - 2.0) <= FRAME + 1e-9, noise


def test_tool_passing_over_a_bolt_is_not_an_event(study, rig):
    script = Script(duration=20.0)
    for tag, xy in {**HOME, **BOXES}.items():
        script.rest(tag, xy)
    script.move(12, 2.0, 3.0, DEST[12])
    script.move(13, 4.0, 5.0, DEST[13])
    over = (DEST[12][0] + 0.5, DEST[12][1])
    # hovers 1.5 s over the long bolt (less than the 2 s dwell), then screws the short bolt
    script.move(16, 7.0, 8.0, over).move(16, 9.5, 10.0, DEST[13])
    script.move(16, 13.0, 14.0, HOME[16])
    script.hide(12, 8.0, 9.5).hide(13, 10.0, 13.0)
    events = events_of(script.detections(noise_cm=0.1), rig)
    assert [(e.kind, e.action) for e in events] == [("place", 0), ("place", 1), ("tool", 4)]
    assert events[-1].tags == (16, 13)


def test_two_bolts_close_together(study, rig):
    """Actual task: bolts 23 and 24 lie 4.5 cm apart; each dwell goes to the bolt under the head."""
    script = Script(duration=30.0)
    homes = {21: (9, 12), 23: (20, 12), 24: (31, 12), 33: (31, 66), 20: (68, 36), 32: (100, 58)}
    for tag, xy in homes.items():
        script.rest(tag, xy)
    wing, b23, b24 = (80.0, 30.0), (88.0, 22.0), (88.0, 26.5)
    script.move(21, 2.0, 3.0, wing).move(23, 4.5, 5.5, b23).move(24, 7.0, 8.0, b24)
    script.move(33, 10.0, 11.0, (b24[0] + 0.6, b24[1] - 0.8))  # 3.7 cm from bolt 23 too
    script.move(33, 14.0, 14.6, (b23[0] - 0.5, b23[1] + 0.4))
    script.move(33, 17.6, 18.6, homes[33])
    script.hide(24, 10.9, 14.1).hide(23, 14.5, 17.7)
    events = events_of(script.detections(task="actual", noise_cm=0.1), rig, "actual")
    assert [(e.action, e.tags) for e in events] == [
        (0, (21, 20)), (2, (23, 21)), (2, (24, 21)), (4, (33, 24)), (4, (33, 23))]
    first, second = events[3:]
    assert first.t_end < second.t_start


def test_positions_without_corner_tags_or_image_columns(study, rig):
    script, truth = canonical_script()
    full = script.detections(corners=False)
    slim = full[["frame", "t_ns", "tag_id", "table_x_cm", "table_y_cm", "accepted"]]
    seg = segment(slim, study, rig)
    assert list(seg.actions["action_id"]) == [s.action for s in truth]
    # only the times of the hidden carries are in doubt (test_canonical_session_with_hidden_carries)
    assert all(list(f) in ([], ["uncertain_time"]) for f in seg.actions["flags"])


def test_rejected_detections_and_unknown_ids_are_ignored(study, rig):
    script, truth = canonical_script()
    clean = segment(script.detections(), study, rig)
    # a stray tag with a task id (rejected as a teleport), and an unknown id resting near box 10
    frames = np.arange(60, 200)
    fake = pd.DataFrame({
        "participant": "P01", "task": "canonical", "frame": np.concatenate([frames, frames]),
        "t_ns": T0_NS + np.round(np.concatenate([frames, frames]) / FPS * 1e9).astype(np.int64),
        "tag_id": [15] * len(frames) + [211] * len(frames), "cx": 0.0, "cy": 0.0,
        "corners": [[0.0] * 8] * (2 * len(frames)), "decision_margin": 20.0, "hamming": 1,
        "table_x_cm": 70.0, "table_y_cm": 40.0, "accepted": [False] * len(frames) + [True] * len(frames),
        "reject_reason": ["teleport"] * len(frames) + [None] * len(frames),
    })
    seg = segment(script.detections(extra=fake), study, rig)
    pd.testing.assert_frame_equal(seg.actions, clean.actions)
    assert seg.quality["rejected_detections"] == {"teleport": len(frames)}


def test_recording_without_task_tags_is_an_input_error(study, rig):
    script, _ = canonical_script()
    detections = script.detections()
    with pytest.raises(InputError, match="none of the task's tags"):
        segment(detections[detections["tag_id"] < 4], study, rig)
    with pytest.raises(InputError, match="none of the task's tags"):
        segment(detections, study, rig, task="actual")


def test_missed_event_is_inferred_and_flagged(study, rig):
    # the short-bolt screwing lasts 1.2 s: below the 2 s dwell, so no event
    script, truth = canonical_script(dwells={4: 1.2})
    seg = segment(script.detections(), study, rig)
    assert [e.action for e in seg.events] == [0, 1, 2, 3, 5]
    actions = seg.actions
    # inserted into the longest idle gap: where the short screwing happened
    assert list(actions["action_id"]) == [0, 1, 2, 3, 4, 5]
    inferred = actions[actions["flags"].map(lambda f: "inferred" in f)]
    assert list(inferred["action_id"]) == [4]
    row = inferred.iloc[0]
    assert "low_confidence" in row["flags"] and list(row["evidence_tags"]) == []
    before, after = actions.iloc[row["step"] - 1], actions.iloc[row["step"] + 1]
    assert row["t_start"] == pytest.approx(before["t_end"])
    assert row["t_end"] == pytest.approx(after["t_start"])
    # its times may lie anywhere in the gap it fills (6.2 s): uncertain too
    assert (row["t_start_lo"], row["t_start_hi"]) == (before["t_end"], after["t_start"])
    assert (row["t_end_lo"], row["t_end_hi"]) == (before["t_end"], after["t_start"])
    flagged = {s["step"]: s["flags"] for s in seg.quality["flagged_steps"]}
    assert flagged[row["step"]] == ["inferred", "low_confidence", "uncertain_time"]


# --------------------------------------------------------------------------- outputs


def test_outputs_parquet_quality_and_mcap_channel(study, rig, tmp_path):
    script, truth = canonical_script()
    seg = segment(script.detections(), study, rig,
                  detect_quality={"homography": {"reprojection_error_px": 0.8, "bumps": 0, "segments": []},
                                  "rejected": {"low_margin": 3}})
    assert seg.quality["homography"] == {"reprojection_error_px": 0.8, "bumps": 0}
    assert seg.quality["rejected_detections"] == {"low_margin": 3}
    assert seg.quality["tag_visibility"]["16"]["visible_fraction"] == 1.0
    assert seg.quality["tag_visibility"]["12"]["visible_fraction"] < 1.0  # hidden while carried
    source = write_video(tmp_path / "src.mp4", frames=20)
    mcap_path = tmp_path / "canonical.mcap"
    ingest_recording(source, mcap_path, participant="P01", task="canonical", start_time_ns=T0_NS)
    parquet, quality = tmp_path / "out" / "actions.parquet", tmp_path / "out" / "canonical.quality.json"
    write_segmentation(mcap_path, seg, parquet, quality_path=quality, provenance={"stage": "segment"})

    table = pq.read_table(parquet)
    assert table.schema.names == table_schema("actions").names
    assert table.schema.field("flags").type == table_schema("actions").field("flags").type
    assert read_provenance(parquet) == {"stage": "segment"}
    assert table.column("action_id").to_pylist() == [s.action for s in truth]
    assert json.loads(quality.read_text())["events"] == len(truth)

    schema = json.loads((schema_dir() / "mcap" / "action_segment.schema.json").read_text())
    with mcap_path.open("rb") as handle:
        messages = [(c, m) for _, c, m in make_reader(handle).iter_messages(topics=[SEGMENTS_TOPIC])]
    assert len(messages) == len(truth)
    for (channel, message), row in zip(messages, seg.actions.itertuples(), strict=True):
        payload = json.loads(message.data)
        jsonschema.validate(payload, schema)
        assert channel.message_encoding == "json"
        assert payload["step"] == row.step and payload["action"] == row.action
        assert message.log_time == T0_NS + round(row.t_end * 1e9)
    # re-running replaces the channel instead of adding a second copy
    write_segmentation(mcap_path, seg, parquet, quality_path=quality, provenance={"stage": "segment"})
    with mcap_path.open("rb") as handle:
        assert sum(1 for _ in make_reader(handle).iter_messages(topics=[SEGMENTS_TOPIC])) == len(truth)


def test_frame_times_from_detect_define_the_grid(study, rig):
    script, truth = canonical_script()
    detections = script.detections()
    n = int(detections["frame"].max()) + 1 + 45  # 1.5 s of frames at the end where no tag was seen
    times = T0_NS + np.round(np.arange(n) / FPS * 1e9).astype(np.int64)
    seg = segment(detections[detections["frame"] < n - 45], study, rig, frame_times_ns=times)
    assert seg.quality["frames"] == n
    assert list(seg.actions["action_id"]) == [s.action for s in truth]
    assert seg.t0_ns == T0_NS


@pytest.mark.parametrize(("task", "sequence"), [
    ("canonical", [0, 3, 1, 5, 2, 4]),
    ("actual", [0, 2, 1, 2, 3, 4, 2, 2, 5, 4, 4, 4, 6, 6, 6, 6, 7]),
])
def test_simulated_plans_segment_to_their_truth(study, rig, task, sequence):
    from pipeline.simulate.scene import plan_recording

    plan = plan_recording(rig, task, sequence, rng=np.random.default_rng(11))
    truth = plan.truth()
    seg = segment(plan_detections(plan, rig, task, seed=11), study, rig, task=task)
    actions = seg.actions
    assert list(actions["action_id"]) == sequence
    # the hand hides a part from the grasp until just before it lands: when it left storage
    # is known only to that second or so (uncertain_time); the rest is seen
    assert all(list(f) in ([], ["uncertain_time"]) for f in actions["flags"])
    for row, true in zip(actions.itertuples(), truth.itertuples(), strict=True):
        if "@" in true.objects:  # tool: the dwell is seen directly
            assert row.evidence_tags == [int(x) for x in true.objects.split("@")]
            assert abs(row.t_start - true.t_start) < 0.1 and abs(row.t_end - true.t_end) < 0.1
            assert list(row.flags) == []
        else:  # place: the hand hides the part while carried; the span ends as it settles
            assert row.evidence_tags[0] == int(true.objects)
            # the start: where the evidence leaves it, or (a short interval) where it cannot be
            # 0.5 s off wherever in the interval the truth lies
            assert abs(row.t_start - true.t_start) <= 0.5 or "uncertain_time" in row.flags
            assert true.t_start - 1.0 < row.t_start <= max(true.t_start + FRAME, row.t_start_hi - 0.5 + FRAME)
            # the part is in view as it settles: its stillness is found from frame-rate samples
            # of a decelerating track, so up to two frames early; the contract allows 0.5 s late
            assert true.t_end - 2 * FRAME <= row.t_end < true.t_end + 0.5
            assert row.t_start_lo <= true.t_start <= row.t_start_hi
            assert list(row.flags) == (["uncertain_time"] if row.t_start_hi - row.t_start > 0.5 else [])
