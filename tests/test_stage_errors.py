"""Bad input to the video stages through the CLI: one line, exit code 2, no partial output;
a recording a stage cannot use: one line, exit code 1 (the others go on)."""

from __future__ import annotations

import shutil

import pandas as pd

from pipeline.cli import main
from pipeline.ingest.stage import ingest_recording
from pipeline.io.mcap_rewrite import rewrite_mcap
from tests.builders import canonical_script
from tests.video_fixtures import write_video

MANIFEST = 'participant = "P01"\n[recordings.canonical]\nvideo = "canonical.mp4"\n'


def session(tmp_path):
    folder = tmp_path / "P01"
    folder.mkdir()
    write_video(folder / "canonical.mp4", frames=30)
    (folder / "session.toml").write_text(MANIFEST)
    return folder


def error_of(capsys, *argv) -> str:
    assert main(list(argv)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err
    return err


def failure_of(capsys, *argv) -> str:
    """A recording failed: exit 1, its outcome line on stdout, nothing on stderr."""
    assert main(list(argv)) == 1
    printed = capsys.readouterr()
    assert printed.err == ""
    [line] = [text for text in printed.out.splitlines() if ": failed (" in text]
    return line


def test_video_without_corner_tags(tmp_path, capsys):
    folder, out = session(tmp_path), tmp_path / "out"
    assert main(["ingest", str(folder), "--out", str(out)]) == 0
    err = failure_of(capsys, "detect", str(folder), "--out", str(out))
    assert "canonical.mcap" in err and "corner tags" in err
    assert not (out / "P01" / "canonical.detections.parquet").exists()


def test_mcap_without_a_video_channel(tmp_path, capsys):
    folder, out = session(tmp_path), tmp_path / "out"
    ingest_recording(folder / "canonical.mp4", out / "P01" / "canonical.mcap", participant="P01",
                     task="canonical")
    rewrite_mcap(out / "P01" / "canonical.mcap", replace_topics=["/overhead/video"])
    err = failure_of(capsys, "detect", str(folder), "--out", str(out), "--force")
    assert "/overhead/video" in err and "pipeline ingest" in err


def test_infeasible_corrections(study, tmp_path, capsys):
    folder, out = session(tmp_path), tmp_path / "out"
    script, _ = canonical_script()
    detections = script.detections()
    (out / "P01").mkdir(parents=True)
    detections.to_parquet(out / "P01" / "canonical.detections.parquet")
    (folder / "corrections.toml").write_text('[[canonical]]\nstep = 0\naction = "screw long bolt"\n')
    err = error_of(capsys, "segment", str(folder), "--out", str(out))
    assert "corrections.toml: canonical[0]" in err and "infeasible" in err
    assert not (out / "P01" / "canonical.actions.parquet").exists()
    (folder / "corrections.toml").write_text('[[canonical]]\nstep = 5\naction = "insert long wire"\n')
    assert main(["segment", str(folder), "--out", str(out)]) == 0
    actions = pd.read_parquet(out / "P01" / "canonical.actions.parquet")
    assert actions.loc[5, "corrected"] and "corrected" in actions.loc[5, "flags"]


def test_an_unreadable_mcap_fails_its_recording_and_detect_goes_on(tagged_clip, tmp_path, capsys):
    folder, out = tmp_path / "P01", tmp_path / "out"
    folder.mkdir()
    for task in ("canonical", "actual"):
        shutil.copy(tagged_clip, folder / f"{task}.mp4")
    (folder / "session.toml").write_text(MANIFEST + '[recordings.actual]\nvideo = "actual.mp4"\n')
    assert main(["ingest", str(folder), "--out", str(out)]) == 0
    damaged = out / "P01" / "actual.mcap"
    data = damaged.read_bytes()
    damaged.write_bytes(data[: len(data) // 2])  # as a copy cut short would leave it
    capsys.readouterr()
    line = failure_of(capsys, "detect", str(folder), "--out", str(out))
    assert "detect P01 actual: failed" in line and "actual.mcap" in line and "not a readable MCAP" in line
    assert (out / "P01" / "canonical.detections.parquet").is_file()
    assert not (out / "P01" / "actual.detections.parquet").exists()
    assert damaged.read_bytes() == data[: len(data) // 2]  # the damaged input is left as it was
