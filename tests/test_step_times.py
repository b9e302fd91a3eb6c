"""Times that are either right or flagged: each step's interval from the evidence,
`uncertain_time`, and steps that never overlap (decoding, corrections, the writer)."""

from __future__ import annotations

import textwrap

import numpy as np
import pandas as pd
import pytest

from pipeline.accuracy import score_recording
from pipeline.model.errors import InputError
from pipeline.model.tasks import build_task_graph
from pipeline.segment.corrections import load_corrections
from pipeline.segment.decode import DecodeParams, Step, decode, flag_time, overlaps
from pipeline.segment.editing import Change, edit_corrections
from pipeline.segment.events import MAX_HAND_SPEED_CM_S, Candidate, Event, detect_events
from pipeline.segment.stage import (
    BOUND_COLUMNS,
    Segmentation,
    actions_frame,
    build_tracks,
    check_steps,
    recording_timeline,
    segment_recording,
    steps_from_alignment,
    write_segmentation,
)
from pipeline.segment.tracks import build_timeline
from tests.builders import BOXES, DEST, FPS, HOME, PLACE, TOOL, Script, canonical_script

FRAME = 1.0 / FPS


def t(frame: int) -> float:
    """The time of a frame of the scripted recordings (30 fps from 0)."""
    return frame / FPS


def bench(duration: float) -> Script:
    """The canonical task's objects at home (parts in storage, boxes on the bench)."""
    script = Script(duration=duration)
    for tag, xy in {**HOME, **BOXES}.items():
        script.rest(tag, xy)
    return script


def events_of(script: Script, rig) -> list[Event]:
    detections = script.detections()
    timeline = build_timeline(detections["frame"].to_numpy(), detections["t_ns"].to_numpy())
    tracks = build_tracks(detections, timeline, rig.tasks["canonical"].tag_ids, rig)
    return detect_events(tracks, timeline, rig, task_key="canonical")


def segment(detections: pd.DataFrame, study, **kwargs) -> Segmentation:
    return segment_recording(detections, study, task="canonical", participant="P01", **kwargs)


# --------------------------------------------------------------------------- intervals by hand


def test_a_carry_in_view_is_timed_to_a_frame(study, rig):
    # at rest in storage up to frame 60, 2.3 cm a frame to the bench, at rest from frame 90
    (event,) = events_of(bench(8.0).move(12, 2.0, 3.0, DEST[12]), rig)
    assert (event.frame_start, event.frame_end) == (60, 90)
    assert event.start_bounds == pytest.approx((t(60), t(61)))  # last at rest, first moving
    assert event.end_bounds == pytest.approx((t(89), t(90)))    # last moving, first at rest


def test_a_hidden_carry_leaves_both_times_in_doubt(study, rig):
    # the hand covers the part over frames 54..99: last seen in storage at 53, next at rest at 100
    (event,) = events_of(bench(8.0).move(12, 2.0, 3.0, DEST[12]).hide(12, 1.79, 3.31), rig)
    assert (event.frame_start, event.frame_end) == (53, 100)
    assert event.start_bounds == pytest.approx((t(53), t(100)))
    assert event.end_bounds == pytest.approx((t(53), t(100)))


def test_a_part_hidden_as_it_arrives_ends_at_the_last_motion_seen(study, rig):
    """The other hand covers the part 3 frames before it stops, for 3 s: the place ends where
    it was last seen moving (frame 86), its interval reaching to the first sight at rest (181)."""
    script = bench(9.0).move(12, 2.0, 3.0, DEST[12]).hide(12, 2.89, 6.01)
    (event,) = events_of(script, rig)
    assert (event.frame_start, event.frame_end) == (60, 86)
    assert event.end_bounds == pytest.approx((t(86), t(181)))
    actions = segment(script.detections(), study).actions
    (row,) = actions[actions["evidence_tags"].map(lambda tags: list(tags) == [12, 10])].itertuples()
    assert row.t_end == pytest.approx(t(86)) and abs(row.t_end - 3.0) < 0.5
    assert (row.t_end_lo, row.t_end_hi) == pytest.approx((t(86), t(181)))
    assert "uncertain_time" in row.flags  # it may have settled up to 3.2 s later


def test_a_tool_dwell_is_bounded_by_the_sightings_around_its_edges(study, rig):
    script = bench(10.0).move(12, 2.0, 3.0, DEST[12])
    head = (DEST[12][0] + 0.8, DEST[12][1] - 0.6)
    script.move(16, 4.0, 5.0, head).move(16, 8.0, 9.0, HOME[16]).hide(12, 4.9, 8.1)
    # the tool is out of sight over frames 138..147 as it arrives and 240..249 as it leaves
    script.hide(16, 4.59, 4.91).hide(16, 7.99, 8.31)
    place, tool = events_of(script, rig)
    assert tool.kind == "tool" and tool.action == 3
    assert (tool.frame_start, tool.frame_end) == (147, 242)
    # the sighting out of reach before (after) the gap: it needed the way to the reach (from it)
    # at the fastest a hand moves
    way = {f: (float(np.hypot(*(script.position(16, np.array([t(f)]))[0] - DEST[12])))
               - rig.thresholds.tool_radius_cm) / MAX_HAND_SPEED_CM_S for f in (137, 250)}
    assert tool.start_bounds == pytest.approx((t(137) + way[137], t(148)))
    assert tool.end_bounds == pytest.approx((t(239), t(250) - way[250]))
    steps = segment(script.detections(), study).actions
    row = steps[steps["action_id"] == 3].iloc[0]
    assert [row[c] for c in BOUND_COLUMNS] == pytest.approx(
        [t(137) + way[137], t(148), t(239), t(250) - way[250]])
    # 0.33 s unseen at either edge: no time can be more than 0.5 s off
    assert "uncertain_time" not in row["flags"]


def test_a_dwell_split_by_a_long_gap_is_flagged_not_ended_at_the_gap(study, rig):
    """The screwdriver at the bolt from 5 s to 11 s, unseen over 7.5..8.2 s (longer than
    `max_gap_s`) and seen within reach on both sides: the step ends at the gap (the part after
    it is no new action), but its end may lie anywhere up to the first sighting out of reach,
    so it is flagged, never reported confidently 3 s early."""
    script = bench(14.0).move(12, 2.0, 3.0, DEST[12])
    head = (DEST[12][0] + 0.8, DEST[12][1] - 0.6)
    script.move(16, 4.0, 5.0, head).move(16, 11.0, 12.0, HOME[16]).hide(12, 4.9, 11.1)
    script.hide(16, 7.5, 8.2)
    assert rig.thresholds.max_gap_s < 8.2 - 7.5
    frames = np.arange(int(14.0 * FPS))
    reach = np.hypot(*(script.position(16, frames / FPS) - DEST[12]).T) < rig.thresholds.tool_radius_cm
    leaves = t(int(np.flatnonzero(reach)[-1]))  # the truth: the last frame within reach
    (tool,) = [e for e in events_of(script, rig) if e.kind == "tool"]
    assert tool.end_bounds[0] <= 7.5 + FRAME and tool.end_bounds[0] <= leaves <= tool.end_bounds[1]
    row = segment(script.detections(), study).actions.set_index("action_id").loc[3]
    assert row.t_end_lo <= leaves <= row.t_end_hi and abs(row.t_end - leaves) > 0.5
    assert "uncertain_time" in row["flags"]


def test_a_dwell_with_no_sighting_out_of_reach_before_it_may_have_begun_at_the_start(study, rig):
    """The bolt's part hidden until 10 s (its place unknown before), the screwdriver seen at
    home until 9.5 s, then unseen until it is at the bolt at 12 s: no sighting before the dwell
    is known to be out of reach, so its start may lie anywhere back to the recording's start
    (the recording bounds it), and it is flagged, never reported as exactly 12 s."""
    script = bench(16.0).move(12, 2.0, 3.0, DEST[12])
    head = (DEST[12][0] + 0.8, DEST[12][1] - 0.6)
    script.move(16, 9.5, 9.8, head).move(16, 14.0, 15.0, HOME[16]).hide(12, 0.0, 10.0)
    script.hide(16, 9.55, 12.0)
    (tool,) = [e for e in events_of(script, rig) if e.kind == "tool"]
    assert tool.t_start >= 12.0 - FRAME  # first seen within reach at 12 s
    assert tool.start_bounds[0] == pytest.approx(0.0)  # the truth, 9.8 s, lies within
    row = segment(script.detections(), study).actions.set_index("action_id").loc[3]
    assert row.t_start_lo <= 9.8 <= row.t_start_hi
    assert "uncertain_time" in row["flags"]


def test_the_flag_is_the_rule_max_t_minus_lo_hi_minus_t_over_half_a_second():
    def step(t_start, t_end, start_bounds, end_bounds, flags=()):
        return Step(0, t_start, t_end, 0.9, flags, start_bounds=start_bounds, end_bounds=end_bounds)

    assert flag_time(step(1.0, 2.0, (0.5, 1.5), (2.0, 2.5))).flags == ()   # 0.5 s either way: right
    assert flag_time(step(1.0, 2.0, (0.49, 1.0), (2.0, 2.0))).flags == ("uncertain_time",)
    assert flag_time(step(1.0, 2.0, (1.0, 1.0), (1.9, 2.51))).flags == ("uncertain_time",)
    # a step that became certain (a person gave its times) loses the flag; others keep their order
    assert flag_time(step(1.0, 2.0, None, None, ("uncertain_time", "corrected"))).flags == ("corrected",)
    assert flag_time(step(1.0, 2.0, (0.0, 1.0), None, ("uncertain_time", "corrected"))).flags == (
        "uncertain_time", "corrected")


# --------------------------------------------------------------------------- the recording's edges


def test_actions_at_the_edges_of_the_recording_are_found_like_any_other(study):
    """A place starting 1 s after the first frame, a tool dwell ending 2 s before the last."""
    script, truth = canonical_script((0, 1, 2, 5, 3, 4), hide_carry=False, lead_s=1.0, tail_s=2.0)
    detections = script.detections(noise_cm=0.1, seed=4)
    assert detections["t_ns"].max() - detections["t_ns"].min() == pytest.approx(
        (truth[-1].t_end + 2.0) * 1e9, abs=1e7)
    actions = segment(detections, study).actions
    assert list(actions["action_id"]) == [s.action for s in truth]
    assert not any(actions["flags"])  # the carries are in view: every time is known
    first, last = actions.iloc[0], actions.iloc[-1]
    assert abs(first["t_start"] - 1.0) <= 2 * FRAME and abs(first["t_end"] - truth[0].t_end) <= 2 * FRAME
    assert abs(last["t_start"] - truth[-1].t_start) < 0.15 and abs(last["t_end"] - truth[-1].t_end) < 0.15
    assert list(last["evidence_tags"]) == [16, TOOL[4]]


# --------------------------------------------------------------------------- never an overlap


def _random_events(rng: np.random.Generator, n_actions: int) -> list[Event]:
    """Events with random spans (often overlapping), bounds and candidates, in t_end order
    as `detect_events` gives them."""
    events = []
    for _ in range(int(rng.integers(0, 2 * n_actions + 3))):
        start = float(rng.uniform(0.0, 60.0))
        end = start + float(rng.exponential(2.0))
        pad = rng.exponential(0.4, 4)
        actions = rng.choice(n_actions, size=int(rng.integers(1, 4)), replace=False)
        confidences = np.sort(rng.uniform(0.01, 1.0, actions.size))[::-1]
        candidates = tuple(Candidate(int(a), float(c), ()) for a, c in zip(actions, confidences, strict=True))
        events.append(Event("tool", candidates, start, end, round(start * FPS), round(end * FPS), {},
                            (start - pad[0], start + pad[1]), (end - pad[2], end + pad[3])))
    return sorted(events, key=lambda e: (e.t_end, e.t_start, e.action))


def _check(steps: list[Step]) -> None:
    assert overlaps(steps) == []
    for s in steps:
        s_lo, s_hi, e_lo, e_hi = s.bounds()
        assert s.t_start <= s.t_end
        assert (s.time_uncertainty > 0.5 + 1e-9) == ("uncertain_time" in s.flags)
        assert s_lo <= s.t_start <= s_hi and e_lo <= s.t_end <= e_hi


@pytest.mark.parametrize("task", ["canonical", "actual"])
def test_decoding_random_events_never_makes_steps_overlap(study, task):
    rng = np.random.default_rng([19, len(task)])
    spec = study.tasks[task]
    graph = build_task_graph(spec)
    timeline = build_timeline(np.arange(int(62 * FPS)), np.round(np.arange(int(62 * FPS)) / FPS * 1e9))
    params = DecodeParams()
    overlapping, cases = 0, 100
    for _ in range(cases):
        events = _random_events(rng, len(spec.actions))
        overlapping += any(a.t_end > b.t_start for a, b in zip(events, events[1:], strict=False))
        alignment = decode(graph, [[(c.action, c.confidence) for c in e.candidates] for e in events], params)
        steps = steps_from_alignment(alignment, events, timeline, params=params)
        _check(steps)
        check_steps(actions_frame(steps, spec, "P01"))
    assert overlapping > cases // 3  # the events overlapped, and the steps still do not


def _random_script(rng: np.random.Generator) -> Script:
    """Parts carried to random spots near their anchors and tool dwells on random parts, at
    random times (so often at once), with random hidden spells and jitter."""
    duration = float(rng.uniform(15.0, 30.0))
    script = bench(duration)
    for tag in PLACE.values():
        if rng.random() < 0.85:
            t0 = float(rng.uniform(0.5, duration - 4.0))
            spot = np.add(DEST[tag], rng.uniform(-6.0, 6.0, 2))
            script.move(tag, t0, t0 + float(rng.uniform(0.3, 1.5)), spot)
    visits = sorted(rng.uniform(2.0, duration - 3.0, int(rng.integers(0, 4))))
    for t0 in visits:
        if script.keys[16][-1][0] >= t0:
            continue
        target = DEST[int(rng.choice(list(TOOL.values())))]
        head = np.add(target, rng.uniform(-2.0, 2.0, 2))
        arrive = t0 + float(rng.uniform(0.3, 1.0))
        leave = arrive + float(rng.uniform(1.0, 4.0))
        script.move(16, t0, arrive, head).move(16, leave, leave + 0.5, HOME[16])
    for tag in [*PLACE.values(), 16]:
        for _ in range(int(rng.integers(0, 3))):
            t0 = float(rng.uniform(0.0, duration))
            script.hide(tag, t0, t0 + float(rng.exponential(1.0)))
    return script


def test_segmenting_random_detection_tracks_never_makes_steps_overlap(study):
    rng = np.random.default_rng(1919)
    overlapping = 0
    for case in range(30):
        detections = _random_script(rng).detections(noise_cm=float(rng.uniform(0.0, 0.3)), seed=case)
        seg = segment(detections, study)
        overlapping += any(a.t_end > b.t_start for a, b in zip(seg.events, seg.events[1:], strict=False))
        _check(list(seg.steps))
        check_steps(seg.actions)
    assert overlapping >= 3  # some recordings had overlapping evidence to separate


def test_overlapping_evidence_is_cut_in_the_middle_and_flagged(study):
    """Two dwells whose evidence overlaps by 2 s: both are cut at the middle, and the cut
    times' intervals reach back to the evidence, so both steps are flagged."""
    spec = study.tasks["canonical"]
    events = [Event("tool", (Candidate(3, 0.9, ()),), 10.0, 14.0, 300, 420, {}, (10.0, 10.0), (14.0, 14.0)),
              Event("tool", (Candidate(4, 0.9, ()),), 12.0, 16.0, 360, 480, {}, (12.0, 12.0), (16.0, 16.0))]
    timeline = build_timeline(np.arange(600), np.round(np.arange(600) / FPS * 1e9))
    alignment = decode(build_task_graph(spec), [[(0, 0.9)], [(1, 0.9)], [(2, 0.9)], [(3, 0.9)], [(4, 0.9)],
                                                 [(5, 0.9)]])
    assert alignment.sequence == (0, 1, 2, 3, 4, 5)
    placed = [Event("place", (Candidate(a, 0.9, ()),), 2.0 * a, 2.0 * a + 1, 0, 0, {}) for a in (0, 1, 2)]
    steps = steps_from_alignment(alignment, [*placed, *events, Event(
        "place", (Candidate(5, 0.9, ()),), 17.0, 18.0, 510, 540, {})], timeline, params=DecodeParams())
    screw_long, screw_short = steps[3], steps[4]
    assert screw_long.t_end == screw_short.t_start == 13.0
    assert screw_long.bounds()[2:] == (13.0, 14.0) and screw_short.bounds()[:2] == (12.0, 13.0)
    assert "uncertain_time" in screw_long.flags and "uncertain_time" in screw_short.flags


def test_the_writer_refuses_overlapping_steps_and_leaves_nothing(study, tmp_path):
    script, _ = canonical_script()
    seg = segment(script.detections(), study)
    actions = seg.actions.copy()
    actions.loc[2, ["t_end", "t_end_hi"]] = actions.loc[3, "t_start"] + 0.2
    parquet, quality = tmp_path / "canonical.actions.parquet", tmp_path / "canonical.quality.json"
    with pytest.raises(AssertionError, match="steps 2 and 3 overlap"):
        write_segmentation(None, Segmentation(actions, seg.events, seg.quality), parquet,
                           quality_path=quality, provenance={})
    assert list(tmp_path.iterdir()) == []
    outside = seg.actions.copy()
    outside.loc[1, "t_start_lo"] = outside.loc[1, "t_start"] + 0.1
    with pytest.raises(AssertionError, match="step 1: a time outside its interval"):
        check_steps(outside)


# --------------------------------------------------------------------------- corrections


def corrected(tmp_path, study, detections, text: str) -> Segmentation:
    (tmp_path / "corrections.toml").write_text(textwrap.dedent(text))
    return segment(detections, study, corrections=load_corrections(tmp_path, study))


@pytest.mark.parametrize(("text", "where"), [
    ("[[canonical]]\nstep = 2\nt_end = 11.0\n", "canonical[0].t_end"),
    ("[[canonical]]\nstep = 3\nt_start = 8.0\n", "canonical[0].t_start"),
    ("[[canonical]]\nop = 'insert'\nstep = 3\naction = 'insert long wire'\nt_start = 8.0\nt_end = 9.0\n"
     "[[canonical]]\nstep = 5\nop = 'delete'\n", "canonical[0].t_start"),
])
def test_a_correction_that_would_overlap_a_step_is_refused(tmp_path, study, text, where):
    script, _ = canonical_script()
    with pytest.raises(InputError, match="steps must not overlap") as info:
        corrected(tmp_path, study, script.detections(), text)
    assert info.value.file == str(tmp_path / "corrections.toml") and info.value.where == where


def test_times_a_person_gives_are_certain(tmp_path, study):
    script, _ = canonical_script()
    seg = corrected(tmp_path, study, script.detections(), """
        [[canonical]]
        step = 0
        t_start = 1.9
        t_end = 3.1
        [[canonical]]
        step = 1
        action = "insert short bolt into small box"
        [[canonical]]
        op = "delete"
        step = 2
        [[canonical]]
        op = "insert"
        step = 2
        action = "insert short wire"
    """)
    a = seg.actions
    assert [a.loc[0, c] for c in BOUND_COLUMNS] == [1.9, 1.9, 3.1, 3.1]
    assert list(a.loc[0, "flags"]) == ["corrected"]
    # only the action was checked: the times stay in doubt
    assert list(a.loc[1, "flags"]) == ["uncertain_time", "corrected"]
    # inserted without times: anywhere between its neighbours
    assert (a.loc[2, "t_start_lo"], a.loc[2, "t_end_hi"]) == (a.loc[1, "t_end"], a.loc[3, "t_start"])
    assert list(a.loc[2, "flags"]) == ["corrected", "uncertain_time"]


def test_pipeline_correct_refuses_a_time_that_overlaps_the_next_step(tmp_path, study):
    script, _ = canonical_script()
    detections = script.detections()
    auto = segment(detections, study)
    change = Change("canonical", 2, "adjust", t_end=auto.actions.loc[3, "t_start"] + 0.1)
    with pytest.raises(InputError, match="steps must not overlap") as info:
        edit_corrections(None, tmp_path / "corrections.toml", study, change, auto.steps,
                         recording_timeline(detections), auto.actions, table_current=True,
                         actions_file=tmp_path / "actions.parquet", segment_command="pipeline segment")
    assert info.value.where == "--t-end"
    assert not (tmp_path / "corrections.toml").exists()


# --------------------------------------------------------------------------- accuracy counts timing


def test_a_step_more_than_half_a_second_off_is_wrong(study):
    truth = pd.DataFrame({"step": [0, 1, 2, 3], "action_id": [0, 1, 2, 3],
                          "t_start": [1.0, 3.0, 5.0, 7.0], "t_end": [2.0, 4.0, 6.0, 8.0]})
    found = truth.assign(flags=[[], [], ["uncertain_time"], []], t_start=[1.4, 3.0, 5.0, 7.0],
                         t_end=[2.0, 4.6, 6.7, 8.0])
    score = score_recording(found, truth, "P01", task="canonical", profile="default")
    assert score.exact  # the sequence is right ...
    assert score.mistimed_steps == (1, 2) and score.unflagged_mistimed == (1,)
    assert score.wrong_steps == (1, 2) and score.unflagged_wrong == (1,)  # ... two times are not
    assert score.max_t_end_error_s == pytest.approx(0.7)
    assert score.max_t_start_error_s == pytest.approx(0.4)
    assert score.uncertain_steps == (2,)  # what the harness reports as the fraction flagged
    swapped = found.assign(action_id=[0, 1, 3, 2], t_end=[2.0, 4.0, 6.0, 8.0], flags=[[]] * 4)
    score = score_recording(swapped, truth, "P01", task="canonical", profile="default")
    assert not score.exact and score.mistimed_steps == ()  # times count only where the action is right
    assert score.wrong_steps and score.unflagged_wrong == score.wrong_steps
