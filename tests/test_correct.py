"""`pipeline correct`: a reviewer's step number -> an entry of corrections.toml, and the loop
segment -> correct -> rerun on a rendered session."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.io import hints
from pipeline.model.errors import InputError
from pipeline.model.study import Study
from pipeline.segment.corrections import load_corrections, parse_corrections
from pipeline.segment.editing import Change, Edited, edit_corrections
from pipeline.segment.stage import recording_timeline, segment_recording
from tests.builders import canonical_script, read_rrd
from tests.conftest import SimulatedRun

NAMES = ("insert long bolt into large box", "insert short bolt into small box", "insert short wire",
         "screw long bolt", "screw short bolt", "insert long wire")
ROOT = Path(__file__).resolve().parents[1]
SEGMENT = "pipeline segment S --out O"


# --------------------------------------------------------------------------- the edit, in memory


@pytest.fixture(scope="module")
def detections() -> pd.DataFrame:
    script, _ = canonical_script()
    return script.detections()


def segmented(study, rig, detections, tmp_path: Path, text: str | None):
    """The actions table a reviewer sees once `text` (corrections.toml) is applied."""
    path = tmp_path / "corrections.toml"
    if text is None:
        path.unlink(missing_ok=True)
    else:
        path.write_text(text)
    return segment_recording(detections, study, task="canonical", participant="P01",
                             corrections=load_corrections(tmp_path, study)).actions


def edit(study, rig, detections, tmp_path: Path, text: str | None, change: Change,
         actions: pd.DataFrame | None = None) -> Edited:
    """Edit `text` as `pipeline correct` does, the reviewer looking at the table `text` makes."""
    text = textwrap.dedent(text) if text else None
    auto = segment_recording(detections, study, task="canonical", participant="P01")
    shown = actions if actions is not None else segmented(study, rig, detections, tmp_path, text)
    return edit_corrections(text, tmp_path / "corrections.toml", study, change, auto.steps,
                            recording_timeline(detections), shown, table_current=actions is None,
                            actions_file=tmp_path / "actions.parquet", segment_command=SEGMENT)


def entries(study: Study, text: str) -> list[dict]:
    parse_corrections(tomllib.loads(text), study, Path("corrections.toml"))  # still a valid file
    return tomllib.loads(text).get("canonical", [])


def test_first_change_writes_a_guarded_entry(study, rig, detections, tmp_path) -> None:
    done = edit(study, rig, detections, tmp_path, None,
                Change("canonical", 2, "adjust", t_start=9.0, t_end=10.25))
    assert entries(study, done.text) == [{"step": 2, "t_start": 9.0, "t_end": 10.25, "was": NAMES[2]}]
    assert done.text.startswith("# Corrections of the automatic segmentation")
    assert done.feasible and done.pending is None
    assert (done.steps[2].t_start, done.steps[2].t_end, done.steps[2].corrected) == (9.0, 10.25, True)
    assert "'canonical' step 2 (automatic step 2)" in done.summary
    assert "-> 'insert short wire' (9.00-10.25 s)" in done.summary


def test_step_numbers_are_the_tables_after_earlier_corrections(study, rig, detections, tmp_path) -> None:
    """With a step inserted first and the last one deleted, the table's step 4 is automatic step 3."""
    earlier = """\
        [[canonical]]
        op = "insert"
        step = 0
        action = "insert long wire"
        t_start = 0.5
        t_end = 1.5
        [[canonical]]
        op = "delete"
        step = 5
        """
    shown = segmented(study, rig, detections, tmp_path, textwrap.dedent(earlier))
    assert shown.action_id.tolist() == [5, 0, 1, 2, 3, 4]
    half = edit(study, rig, detections, tmp_path, earlier, Change("canonical", 4, "replace", NAMES[4]))
    assert entries(study, half.text)[2] == {"step": 3, "action": NAMES[4], "was": NAMES[3]}
    # One half of a swap leaves two 'screw short bolt': written, and said so.
    assert not half.feasible and "all 1 repetition(s) of 'screw short bolt'" in half.pending
    # The table is not refreshed in between (it cannot be: the file is infeasible for now):
    # numbered as the file gives the sequence, which a replace does not renumber.
    done = edit(study, rig, detections, tmp_path, half.text, Change("canonical", 5, "replace", NAMES[3]),
                actions=shown)
    assert not done.table_current and not done.renumbered
    assert entries(study, done.text)[3] == {"step": 4, "action": NAMES[3], "was": NAMES[4]}
    assert done.feasible
    assert segmented(study, rig, detections, tmp_path, done.text).action_id.tolist() == [5, 0, 1, 2, 4, 3]


def test_a_second_change_of_a_step_merges_and_comments_stay(study, rig, detections, tmp_path) -> None:
    hand = """\
        # checked by hand on 2026-12-01
        reviewer = "J. Doe"  # the lab's reviewer

        [[canonical]]  # the screwdriver was hidden
        step = 3
        action = "screw short bolt"
        was = "screw long bolt"

        # and its partner
        [[canonical]]
        step = 4
        action = "screw long bolt"
        """
    done = edit(study, rig, detections, tmp_path, hand, Change("canonical", 3, "adjust", t_start=11.0))
    for line in textwrap.dedent(hand).splitlines():
        assert line in done.text  # every hand-written line and comment is still there
    assert entries(study, done.text) == [
        {"step": 3, "action": NAMES[4], "was": NAMES[3], "t_start": 11.0},  # merged, not a second entry
        {"step": 4, "action": NAMES[3]}]
    assert "merged with the earlier entry" in done.summary
    assert tomllib.loads(done.text)["reviewer"] == "J. Doe"


def test_inserted_steps_are_edited_through_their_entry(study, rig, detections, tmp_path) -> None:
    moved = """\
        [[canonical]]
        op = "delete"
        step = 2
        [[canonical]]
        op = "insert"
        step = 2
        action = "insert short wire"
        """
    shown = segmented(study, rig, detections, tmp_path, textwrap.dedent(moved))
    gone = edit(study, rig, detections, tmp_path, moved, Change("canonical", 2, "delete"))
    assert entries(study, gone.text) == [{"op": "delete", "step": 2}]  # the insert entry is dropped
    assert "incomplete: 5 of 6 steps" in gone.pending and gone.renumbered
    assert [line.split()[0] for line in gone.numbered()] == ["0", "1", "2", "3", "4"]
    # Now `pipeline segment` refuses the file until it is feasible again, so the table stays as it
    # was; the next step number is the file's: 2 is where the wire goes back.
    back = edit(study, rig, detections, tmp_path, gone.text, Change("canonical", 2, "insert", NAMES[2]),
                actions=shown)
    assert entries(study, back.text)[1] == {"op": "insert", "step": 3, "action": NAMES[2]}  # before auto 3
    assert back.feasible and [s.action for s in back.steps] == [0, 1, 2, 3, 4, 5]
    # Inserting before an inserted step puts the new entry before it in the file.
    both = edit(study, rig, detections, tmp_path, back.text, Change("canonical", 2, "insert", NAMES[5]))
    assert [e.get("action") for e in entries(study, both.text)] == [None, NAMES[5], NAMES[2]]
    assert [s.action for s in both.steps][:4] == [0, 1, 5, 2]


@pytest.mark.parametrize(("change", "where", "message"), [
    (Change("canonical", 1, "replace", "paint the box"), "--action", "unknown action 'paint the box'"),
    (Change("canonical", 6, "replace", NAMES[1]), "--step", "out of range: the actions table of 'canonical' "
                                                           "has 6 steps (0..5)"),
    (Change("canonical", 7, "insert", NAMES[1]), "--step", "with --insert, 6 appends"),
    (Change("canonical", 0, "replace", NAMES[3]), "--action",
     "'screw long bolt' cannot be step 0 of 'canonical': 'screw long bolt' needs"),
    (Change("canonical", 2, "adjust", t_end=900.0), "--t-end", "after the end of the recording"),
    (Change("canonical", 2, "adjust", t_start=25.0), "--t-start", "step would end"),
    (Change("boxes", 2, "adjust", t_end=9.0), "--task", "unknown task 'boxes'"),
])
def test_bad_changes_are_refused(study, rig, detections, tmp_path, change, where, message) -> None:
    with pytest.raises(InputError) as caught:
        edit(study, rig, detections, tmp_path, None, change)
    assert caught.value.where == where and message in caught.value.message


def test_a_current_table_numbered_otherwise_is_refused(study, rig, detections, tmp_path) -> None:
    """A table made from the same file but another segmentation (say the detections were redone):
    its step numbers would name other steps."""
    other = segment_recording(detections.iloc[: len(detections) // 2], study, task="canonical",
                              participant="P01")
    auto = segment_recording(detections, study, task="canonical", participant="P01")
    assert other.actions.t_end.tolist() != auto.actions.t_end.tolist()
    with pytest.raises(InputError) as caught:
        edit_corrections(None, tmp_path / "corrections.toml", study,
                         Change("canonical", 3, "adjust", t_start=1.0), auto.steps,
                         recording_timeline(detections), other.actions, table_current=True,
                         actions_file=tmp_path / "actions.parquet", segment_command=SEGMENT)
    assert caught.value.file == str(tmp_path / "actions.parquet")
    assert "run `pipeline segment S --out O` first" in caught.value.message


def test_a_table_behind_the_file_numbers_as_the_file_does(study, rig, detections, tmp_path) -> None:
    """An insert written since the table was made: step 3 is then the file's step 3 (automatic 2)."""
    stale = segmented(study, rig, detections, tmp_path, None)
    pending = '[[canonical]]\nop = "insert"\nstep = 0\naction = "insert long wire"\n'
    done = edit(study, rig, detections, tmp_path, pending, Change("canonical", 3, "adjust", t_start=7.0),
                actions=stale)
    assert entries(study, done.text)[1] == {"step": 2, "t_start": 7.0, "was": NAMES[2]}
    assert not done.table_current


def test_a_stale_guard_in_the_file_is_refused(study, rig, detections, tmp_path) -> None:
    wrong = '[[canonical]]\nstep = 3\naction = "screw short bolt"\nwas = "insert short wire"\n'
    shown = segmented(study, rig, detections, tmp_path, None)
    with pytest.raises(InputError) as caught:
        edit(study, rig, detections, tmp_path, wrong, Change("canonical", 1, "adjust", t_start=4.0),
             actions=shown)
    assert caught.value.where == "canonical[0].was"


@pytest.mark.parametrize(("options", "where"), [
    ({"delete": True, "action": "x"}, "--delete"),
    ({"insert": True}, "--insert"),
    ({}, "--step"),
    ({"t_start": -1.0}, "--t-start"),
    ({"t_start": 5.0, "t_end": 4.0}, "--t-end"),
])
def test_options_that_make_no_change(options, where) -> None:
    with pytest.raises(InputError) as caught:
        Change.from_options("actual", 3, **options)
    assert caught.value.where == where


# --------------------------------------------------------------------------- the command and the loop


def session_copy(simulated_run: SimulatedRun, tmp_path: Path) -> tuple[Path, Path]:
    """A session folder (manifest only) and an out/ with what correcting needs (no videos)."""
    session, out, _ = simulated_run
    copy, copy_out = tmp_path / "P03", tmp_path / "out" / "P03"
    copy.mkdir()
    copy_out.mkdir(parents=True)
    shutil.copy2(session / "session.toml", copy)
    for task in ("canonical", "actual"):
        for kind in ("detections.parquet", "actions.parquet", "detect.json"):
            shutil.copy2(out / "P03" / f"{task}.{kind}", copy_out)
    return copy, tmp_path / "out"


def test_refused_change_writes_nothing(simulated_run, tmp_path, capsys) -> None:
    session, out = session_copy(simulated_run, tmp_path)
    assert main(["correct", str(session), "--out", str(out), "--task", "actual", "--step", "0",
                 "--action", "screw propeller base (with nut)"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: --action: 'screw propeller base (with nut)' "
                                                   "cannot be step 0 of 'actual'")
    assert sorted(p.name for p in session.iterdir()) == ["session.toml"]


def test_unwritable_session_folder_is_a_clean_error(simulated_run, tmp_path) -> None:
    session, out = session_copy(simulated_run, tmp_path)
    # valid whatever the segmentation found for step 14 (both ends given)
    original = '# by hand\n[[actual]]\nstep = 14\nt_start = 86.0\nt_end = 89.5\n'
    (session / "corrections.toml").write_text(original)
    session.chmod(0o555)
    try:
        # root ignores permissions: drop the capabilities that let it
        done = subprocess.run(["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner",
                               sys.executable, "-m", "pipeline.cli", "correct", str(session), "--out",
                               str(out), "--task", "actual", "--step", "14", "--t-end", "89.0"],
                              cwd=ROOT, capture_output=True, text=True, timeout=120,
                              env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "CI": "1"})
    finally:
        session.chmod(0o755)
    assert done.returncode == 2, done.stderr + done.stdout
    assert done.stderr.startswith(f"error: {session / 'corrections.toml'}: cannot write corrections")
    assert (session / "corrections.toml").read_text() == original
    assert sorted(p.name for p in session.iterdir()) == ["corrections.toml", "session.toml"]  # no temp file


def test_the_loop_shows_the_corrected_steps_everywhere(corrected_run: dict) -> None:
    session, out, before = corrected_run["session"], corrected_run["out"], corrected_run["before"]
    adjust, half, swap = corrected_run["printed"]
    assert "'actual' step 14 (automatic step 14)" in adjust and "(85.90-89.10 s)" in adjust
    assert "not feasible yet" in half and "not feasible yet" not in swap
    assert f"`{hints.command('pipeline', 'run', session, '--out', out)}`" in swap.replace("\n", "")
    rerun = corrected_run["rerun"]
    assert "ingest P03 actual: up to date" in rerun and "detect P03 actual: up to date" in rerun
    assert "segment P03 actual: written" in rerun

    auto = before["actual.actions"]
    actions = pd.read_parquet(out / "P03" / "actual.actions.parquet")
    swapped = auto.action_id.tolist()
    swapped[7], swapped[8] = swapped[8], swapped[7]
    assert actions.action_id.tolist() == swapped and swapped != auto.action_id.tolist()
    assert actions.loc[14, ["t_start", "t_end"]].tolist() == [85.9, 89.1]
    assert actions.corrected.tolist() == [k in (7, 8, 14) for k in range(17)]
    assert all("corrected" in actions["flags"][k] for k in (7, 8, 14))

    # The transfer tables: the demonstration and the predictions' true actions follow.
    demos = pd.read_parquet(out / "P03" / "demonstrations.parquet").query("task == 'actual'")
    assert demos.action_id.tolist() == swapped and demos.t_start.tolist()[14] == 85.9
    predictions = pd.read_parquet(out / "P03" / "predictions.parquet").query("method == 'paper'")
    old = before["predictions"].query("method == 'paper'")
    assert predictions.true_action_id.tolist() == swapped and old.true_action_id.tolist() != swapped

    # The review: the three spans say [corrected], and each has its warning line.
    rrd = read_rrd(out / "P03" / "review.rrd", only=("/actual/segments",))
    labels = [r["StateChange:state"][0] for r in rrd["/actual/segments/action"] if r.get("StateChange:state")]
    for k in (7, 8, 14):
        [label] = [s for s in labels if s.startswith(f"{k}: ")]
        assert label.endswith("corrected]"), label
    warned = {r["step"] for r in rrd["/actual/segments"] if r.get("TextLog:level") == ["WARN"]}
    assert {7, 8, 14} <= warned
    corrections = tomllib.loads((session / "corrections.toml").read_text())["actual"]
    assert [e["step"] for e in corrections] == [14, 7, 8]
