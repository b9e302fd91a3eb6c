"""`uncertain_time` means what it says: a time whose interval is at most 1 s wide
(less a frame either side) is reported where it cannot be more than 0.5 s off, so it needs no
flag; only a time that may really be further off is flagged."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.segment.decode import Step, centre_times, flag_time
from pipeline.segment.stage import segment_recording
from pipeline.segment.tracks import build_timeline
from tests.builders import BOXES, DEST, FPS, HOME, Script

FRAME = 1.0 / FPS
TIMELINE = build_timeline(np.arange(300), np.round(np.arange(300) / FPS * 1e9).astype(np.int64))


def step(t_start, t_end, start_bounds, end_bounds) -> Step:
    return Step(0, t_start, t_end, 0.9, (), start_bounds=start_bounds, end_bounds=end_bounds)


def test_a_time_at_the_edge_of_a_short_interval_moves_to_where_it_cannot_be_half_a_second_off():
    # the start at the last sighting at rest, 0.8 s before the first seen moving: anywhere
    # in [1.0, 1.8] (or a frame beyond) the truth is within 0.5 s of 1.8 - 0.5 + 1 frame, and
    # not surely within 0.5 s of 1.0
    centred = centre_times(step(1.0, 2.0, (1.0, 1.8), (2.0, 2.3)), TIMELINE)
    assert (centred.t_start, centred.t_end) == pytest.approx((1.3 + FRAME, 2.0))
    assert centred.frame_start == round((1.3 + FRAME) * FPS) and centred.start_bounds == (1.0, 1.8)
    assert flag_time(centred).flags == ()
    assert flag_time(step(1.0, 2.0, (1.0, 1.8), (2.0, 2.3))).flags == ("uncertain_time",)  # as it was


def test_a_time_in_a_wide_interval_stays_where_the_evidence_puts_it_and_is_flagged():
    wide = step(1.0, 3.0, (1.0, 2.2), (3.0, 3.0))
    assert centre_times(wide, TIMELINE) == wide
    assert flag_time(centre_times(wide, TIMELINE)).flags == ("uncertain_time",)
    # 1 s wide: the middle is 0.5 s from either edge, but not from a frame beyond it
    assert centre_times(step(1.0, 3.0, (1.0, 2.0), (3.0, 3.0)), TIMELINE).t_start == 1.0


def test_a_step_as_short_as_its_doubt_is_left_as_it_is():
    # centring would put the start (0.9 .. 1.8 -> 1.33) after the end (1.0 .. 1.3 -> 1.0)
    short = step(1.0, 1.0, (0.9, 1.8), (1.0, 1.3))
    assert centre_times(short, TIMELINE) == short


def test_a_carry_seen_again_mid_way_is_right_and_unflagged(study):
    """The hand covers the part from 0.5 s before it lifts it (at 2.0 s) until mid-carry: it is
    last seen at rest at 1.47 s and next seen moving at 2.33 s. The start is reported a frame
    after 2.33 - 0.5 s (the truth anywhere in the gap is within 0.5 s of it), not at 1.47 s
    (0.53 s early), and carries no flag."""
    script = Script(duration=8.0)
    for tag, xy in {**HOME, **BOXES}.items():
        script.rest(tag, xy)
    script.move(12, 2.0, 3.0, DEST[12]).hide(12, 1.5, 2.3)
    actions = segment_recording(script.detections(), study, task="canonical", participant="P01").actions
    (row,) = actions[actions["evidence_tags"].map(lambda tags: list(tags) == [12, 10])].itertuples()
    assert (row.t_start_lo, row.t_start_hi) == pytest.approx((44 / FPS, 70 / FPS))
    assert row.t_start == pytest.approx(71 / FPS - 0.5)
    assert abs(row.t_start - 2.0) <= 0.5 and abs(row.t_end - 3.0) <= 2 / FPS
    assert "uncertain_time" not in row.flags
