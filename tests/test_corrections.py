"""corrections.toml: replace, insert, delete and retime steps; infeasible fixes are rejected."""

from __future__ import annotations

import textwrap

import pytest

from pipeline.model.errors import InputError
from pipeline.segment.corrections import load_corrections
from pipeline.segment.stage import segment_recording
from tests.builders import FPS, canonical_script


@pytest.fixture(scope="module")
def detections():
    script, _ = canonical_script()
    return script.detections()


def corrected(tmp_path, study, rig, detections, text: str):
    (tmp_path / "corrections.toml").write_text(textwrap.dedent(text))
    corrections = load_corrections(tmp_path, study)
    return segment_recording(detections, study, task="canonical", participant="P01", corrections=corrections)


def test_no_file_means_no_corrections(tmp_path, study):
    assert load_corrections(tmp_path, study) is None


def test_replace_swaps_two_steps(tmp_path, study, rig, detections):
    seg = corrected(tmp_path, study, rig, detections, """
        reviewer = "lab"
        [[canonical]]
        step = 3
        action = "screw short bolt"
        was = "screw long bolt"
        [[canonical]]
        step = 4
        action = 3
        note = "ids work too"
    """)
    a = seg.actions
    assert list(a["action_id"]) == [0, 1, 2, 4, 3, 5]
    assert list(a["corrected"]) == [False, False, False, True, True, False]
    assert list(a["flags"][3]) == ["corrected"] and a["confidence"][3] == 1.0
    assert list(a["evidence_tags"][3]) == [16, 12]  # the evidence stays what was seen
    assert seg.quality["corrections_applied"] == 2


def test_insert_and_delete(tmp_path, study, rig, detections):
    seg = corrected(tmp_path, study, rig, detections, """
        [[canonical]]
        op = "delete"
        step = 5
        [[canonical]]
        op = "insert"
        step = 0
        action = "insert long wire"
        t_start = 0.5
        t_end = 1.5
    """)
    a = seg.actions
    assert list(a["action_id"]) == [5, 0, 1, 2, 3, 4]
    assert list(a["step"]) == list(range(6))
    first = a.iloc[0]
    assert first["corrected"] and list(first["flags"]) == ["corrected"]
    assert (first["t_start"], first["t_end"]) == (0.5, 1.5)
    assert (first["frame_start"], first["frame_end"]) == (round(0.5 * FPS), round(1.5 * FPS))
    assert list(first["evidence_tags"]) == []
    assert not a["corrected"][1:].any()


def test_insert_without_times_sits_between_its_neighbours(tmp_path, study, rig, detections):
    seg = corrected(tmp_path, study, rig, detections, """
        [[canonical]]
        op = "delete"
        step = 2
        [[canonical]]
        op = "insert"
        step = 2
        action = "insert short wire"
    """)
    a = seg.actions
    assert list(a["action_id"]) == [0, 1, 2, 3, 4, 5]
    assert a["t_start"][2] == pytest.approx(a["t_end"][1])
    assert a["t_end"][2] == pytest.approx(a["t_start"][3])
    assert a["corrected"][2] and "corrected" in a["flags"][2]


def test_adjust_times(tmp_path, study, rig, detections):
    seg = corrected(tmp_path, study, rig, detections, """
        [[canonical]]
        step = 0
        t_start = 1.9
    """)
    row = seg.actions.iloc[0]
    assert row["action_id"] == 0 and row["t_start"] == 1.9 and row["frame_start"] == round(1.9 * FPS)
    assert row["corrected"] and list(row["flags"]) == ["corrected"]


@pytest.mark.parametrize(("text", "where", "reason"), [
    # deleting the bolt leaves its screwing without its precondition
    ("[[canonical]]\nop = 'delete'\nstep = 0\n", "canonical[0]",
     "step 2 ('screw long bolt'): 'screw long bolt' needs 'insert long bolt into large box'"),
    ("[[canonical]]\nstep = 0\naction = 'screw long bolt'\n", "canonical[0]",
     "step 0 ('screw long bolt'): 'screw long bolt' needs 'insert long bolt into large box'"),
    ("[[canonical]]\nop = 'insert'\nstep = 6\naction = 'insert long wire'\n", "canonical[0]",
     "all 1 repetition(s) of 'insert long wire' are already done"),
    ("[[canonical]]\nop = 'delete'\nstep = 1\n[[canonical]]\nop = 'delete'\nstep = 4\n", "canonical[0]",
     "incomplete: 4 of 6 steps"),
])
def test_infeasible_corrections_are_rejected(tmp_path, study, rig, detections, text, where, reason):
    with pytest.raises(InputError) as caught:
        corrected(tmp_path, study, rig, detections, text)
    err = caught.value
    assert err.file == str(tmp_path / "corrections.toml")
    assert err.where == where
    assert "infeasible" in err.message and reason in err.message


@pytest.mark.parametrize(("text", "where", "message"), [
    ("[[canonical]]\nop = 'delete'\nstep = 1\naction = 'insert short wire'\n", "canonical[0].action",
     "a delete takes only"),
    ("[[canonical]]\nop = 'adjust'\nstep = 1\naction = 2\n", "canonical[0].action", "times only"),
    ("[[canonical]]\nstep = 1\n", "canonical[0]", "nothing to correct"),
    ("[[canonical]]\nstep = 1\nstepp = 1\naction = 2\n", "canonical[0]", "stepp"),
    ("[[canonical]]\nop = 'insert'\nstep = 1\n", "canonical[0]", "'action' is a required property"),
    ("[[canonical]]\nop = 'move'\nstep = 1\n", "canonical[0].op", "move"),
    ("[[boxes]]\nstep = 1\naction = 2\n", "boxes", "unknown task"),
    ("[[canonical]]\nstep = 1\naction = 'paint the box'\n", "canonical[0].action", "unknown action"),
    ("[[canonical]]\nstep = 1\nt_start = 5.0\nt_end = 4.0\n", "canonical[0].t_end", "before"),
    ("[[canonical]]\nstep = 1\naction = 2\n[[canonical]]\nop = 'delete'\nstep = 1\n", "canonical[1]",
     "already corrected"),
])
def test_malformed_corrections_name_the_key(tmp_path, study, text, where, message):
    (tmp_path / "corrections.toml").write_text(text)
    with pytest.raises(InputError) as caught:
        load_corrections(tmp_path, study)
    assert caught.value.where == where and message in caught.value.message


def test_stale_correction_is_caught_by_its_guard(tmp_path, study, rig, detections):
    with pytest.raises(InputError) as caught:
        corrected(tmp_path, study, rig, detections,
                  "[[canonical]]\nstep = 3\naction = 4\nwas = 'insert long wire'\n")
    assert caught.value.where == "canonical[0].was"
    assert "step 3 is now 'screw long bolt', not 'insert long wire'" in caught.value.message


def test_step_out_of_range(tmp_path, study, rig, detections):
    with pytest.raises(InputError, match=r"canonical\[0\]\.step: step 9 is out of range.*6 steps"):
        corrected(tmp_path, study, rig, detections, "[[canonical]]\nop = 'delete'\nstep = 9\n")


def test_not_toml(tmp_path, study):
    (tmp_path / "corrections.toml").write_text("[[canonical]\n")
    with pytest.raises(InputError, match="not valid TOML"):
        load_corrections(tmp_path, study)
