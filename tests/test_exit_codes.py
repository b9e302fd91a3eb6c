"""Exit codes of the session jobs: every stage reports per recording, a
recording that fails in detect or segment does not stop the others, and the exit code is 1
when any recording failed (2 stays for bad input: manifests, corrections, the study)."""

from __future__ import annotations

import shlex
import shutil
from pathlib import Path

import pandas as pd
import pytest

from tests.builders import annotated_manifest, annotated_sessions, canonical_script, run
from tests.video_fixtures import write_video

TWO_VIDEOS = ('participant = "P01"\n[recordings.canonical]\nvideo = "canonical.mp4"\n'
              '[recordings.actual]\nvideo = "actual.mp4"\n')




def line(lines: list[str], start: str) -> str:
    [found] = [text for text in lines if start in text]
    return found


@pytest.fixture
def half_broken(tagged_clip, tmp_path) -> Path:
    """canonical: a clip detect and segment accept; actual: a video without any tag."""
    folder = tmp_path / "P01"
    folder.mkdir()
    shutil.copy(tagged_clip, folder / "canonical.mp4")
    write_video(folder / "actual.mp4", frames=40)
    (folder / "session.toml").write_text(TWO_VIDEOS)
    return folder


def test_run_goes_on_past_a_recording_detect_cannot_use(half_broken, tmp_path):
    out = tmp_path / "out"
    code, lines, err = run("run", str(half_broken), "--out", str(out))
    assert code == 1 and err == ""
    assert "ingest P01 actual: written" in line(lines, "ingest P01 actual")
    failed = line(lines, "detect P01 actual")
    assert "detect P01 actual: failed (" in failed and "actual.mcap" in failed and "corner tags" in failed
    assert "segment P01 actual: not run (detect failed)" in line(lines, "segment P01 actual")
    assert "detect P01 canonical: written" in line(lines, "detect P01 canonical")
    assert "segment P01 canonical: written" in line(lines, "segment P01 canonical")
    assert (out / "P01" / "canonical.actions.parquet").is_file()
    assert not (out / "P01" / "actual.detections.parquet").exists()
    assert (out / "P01" / "review.rrd").is_file()  # the review shows what there is
    # Resuming: the good recording is up to date, the bad one fails again, same exit code.
    code, lines, _ = run("run", str(half_broken), "--out", str(out))
    assert code == 1
    assert "segment P01 canonical: up to date" in line(lines, "segment P01 canonical")
    assert "detect P01 actual: failed" in line(lines, "detect P01 actual")


def test_detect_alone_reports_per_recording(half_broken, tmp_path):
    out = tmp_path / "out"
    assert run("ingest", str(half_broken), "--out", str(out))[0] == 0
    code, lines, err = run("detect", str(half_broken), "--out", str(out))
    assert code == 1 and err == ""
    assert "detect P01 canonical: written" in line(lines, "detect P01 canonical")
    assert "detect P01 actual: failed" in line(lines, "detect P01 actual")


def test_segment_alone_reports_per_recording(half_broken, tmp_path):
    out = tmp_path / "out"
    (out / "P01").mkdir(parents=True)
    script, _ = canonical_script()
    script.detections().to_parquet(out / "P01" / "canonical.detections.parquet")
    # the actual task's detections lack their table coordinates (e.g. a foreign file)
    script.detections().drop(columns=["table_x_cm"]).to_parquet(out / "P01" / "actual.detections.parquet")
    code, lines, err = run("segment", str(half_broken), "--out", str(out))
    assert code == 1 and err == ""
    assert "segment P01 canonical: written" in line(lines, "segment P01 canonical")
    failed = line(lines, "segment P01 actual")
    assert "segment P01 actual: failed (" in failed and "table_x_cm" in failed
    assert not (out / "P01" / "actual.actions.parquet").exists()


def test_missing_inputs_of_a_stage_are_bad_input_and_nothing_is_done(half_broken, tmp_path):
    """A stage run before the one it needs: exit 2 before any work (no recording half done)."""
    out = tmp_path / "out"
    (out / "P01").mkdir(parents=True)
    script, _ = canonical_script()
    script.detections().to_parquet(out / "P01" / "canonical.detections.parquet")
    code, lines, err = run("segment", str(half_broken), "--out", str(out))
    assert code == 2 and "actual.detections.parquet: missing: run `" in err
    command = err.split("run `", 1)[1].split("` first", 1)[0]  # runnable as printed:
    assert shlex.split(command)[-4:] == ["detect", str(half_broken), "--out", str(out)]
    assert not (out / "P01" / "canonical.actions.parquet").exists()


def test_study_run_writes_the_study_over_the_sessions_that_succeeded(study, tmp_path):
    annotated_sessions(study, tmp_path, 3, seed=2)
    sessions = tmp_path / "sessions"
    write_video(sessions / "P02" / "actual.mp4", frames=40)  # P02's actual task: a video without tags
    (sessions / "P02" / "session.toml").write_text(annotated_manifest(
        "P02", questionnaire="../../data/survey_data.csv", actual='video = "actual.mp4"'))
    out = tmp_path / "out"
    code, lines, err = run("study", "run", str(sessions), "--out", str(out), "--trials", "5")
    assert code == 1 and err == ""
    assert "detect P02 actual: failed" in line(lines, "detect P02 actual")
    assert any("study tables over 2 of 3 sessions; left out: P02 (detect actual failed: error: " in text
               for text in lines)
    weights = pd.read_parquet(out / "study" / "weights.parquet")
    assert sorted(set(weights.participant)) == ["P01", "P03"]
    assert not (out / "P02" / "weights.parquet").exists()
