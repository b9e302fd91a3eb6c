"""The other hand over a part just placed: the part comes to rest, is seen there
for a moment, then the idle hand covers it for seconds; when the hand lifts, the tag is seen a
few millimetres off (a finger's shadow on its edge, the lens). The place is still found and
ends where the part was first seen at rest, not at its first sighting after the hand."""

from __future__ import annotations

import pandas as pd
import pytest

from pipeline.segment.stage import build_tracks, detect_events, segment_recording
from pipeline.segment.tracks import build_timeline
from tests.builders import DEST, FPS, PLACE, canonical_script

SEQUENCE = (0, 1, 4, 3, 2, 5)  # place the short bolt (13), then screw it while the idle hand is on it
BOLT = PLACE[1]
SHIFT_CM = 0.5  # how far off the tag is seen after the hand


def idle_hand_on_the_bolt(seen_s: float, covered_s: float = 5.0):
    """The canonical session of SEQUENCE; the bolt is hidden from `seen_s` after its carry is
    over (the carrying hand lets it be seen 0.3 s after it stops) for `covered_s`."""
    script, truth = canonical_script(SEQUENCE, hide_carry=True)
    place = truth[SEQUENCE.index(1)]
    hand_on = place.t_end + 0.3 + seen_s
    script.hide(BOLT, hand_on, hand_on + covered_s)
    # seen a few mm off once the hand lifts (the bolt does not move again)
    script.keys[BOLT].append((hand_on + covered_s, DEST[BOLT][0] + SHIFT_CM, DEST[BOLT][1]))
    return script, truth, place


def place_event(detections: pd.DataFrame, rig):
    timeline = build_timeline(detections["frame"].to_numpy(), detections["t_ns"].to_numpy())
    tracks = build_tracks(detections, timeline, rig.tasks["canonical"].tag_ids, rig)
    events = detect_events(tracks, timeline, rig, task_key="canonical")
    return next(e for e in events if e.kind == "place" and BOLT in e.tags)


@pytest.mark.parametrize("seen_s", [0.3, 0.6, 1.2])
def test_a_part_covered_moments_after_it_arrives_is_placed_when_it_arrived(study, rig, seen_s):
    script, truth, place = idle_hand_on_the_bolt(seen_s)
    detections = script.detections(noise_cm=0.02, seed=3)
    event = place_event(detections, rig)
    arrived = place.t_end + 0.3  # first frame the bolt is seen at rest
    assert event.t_end == pytest.approx(arrived, abs=1.5 / FPS)
    assert event.end_bounds[1] == pytest.approx(arrived, abs=1.5 / FPS)  # not the sight after the hand
    actions = segment_recording(detections, study, task="canonical", participant="P01").actions
    assert list(actions["action_id"]) == list(SEQUENCE)
    row = actions.iloc[SEQUENCE.index(1)]
    assert "inferred" not in row["flags"] and list(row["evidence_tags"])[0] == BOLT
    assert abs(row["t_end"] - place.t_end) <= 0.5 or "uncertain_time" in row["flags"]
