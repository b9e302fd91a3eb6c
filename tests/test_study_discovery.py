"""Which study a command uses (`--study`, else the first study.toml in the session folder or
above it, else the packaged default), and `pipeline init`'s new study folder."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.model.study import default_study_path, find_study, load_study
from tests.helpers import ROOT


def test_the_packaged_default_is_the_published_study(tmp_path: Path) -> None:
    choice = find_study(tmp_path / "session")
    assert choice.reason == "the packaged default"
    assert choice.path.read_bytes() == (ROOT / "sessions" / "study.toml").read_bytes()


def test_the_first_study_toml_in_the_folder_or_above_wins(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "study.toml").write_text("outer")
    session = tmp_path / "sessions" / "P01"
    session.mkdir(parents=True)
    (session / "session.toml").write_text("")
    assert find_study(session).path == tmp_path / "study.toml"
    assert find_study(session / "session.toml").path == tmp_path / "study.toml"  # the manifest's folder
    assert find_study(session / "not-yet" / "made").path == tmp_path / "study.toml"
    (tmp_path / "sessions" / "study.toml").write_text("inner")
    assert find_study(session).path == tmp_path / "sessions" / "study.toml"
    assert find_study(session, given="other.toml").path == Path("other.toml")
    monkeypatch.chdir(tmp_path)
    choice = find_study(Path("sessions/P01"))
    assert choice.path == Path("sessions/study.toml")  # shown relative to where the user is
    assert choice.line() == "study: sessions/study.toml (found from sessions/P01)"
    assert find_study().path == Path("study.toml")  # no folder: from the current one
    assert load_study.__defaults__ == (None,)


def test_verbose_says_which_study_the_command_used(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["init", "-q", "lab"]) == 0
    assert capsys.readouterr().out == ""  # -q: errors only
    monkeypatch.chdir(tmp_path / "lab")
    session = Path("sessions/real")
    session.mkdir()
    (session / "session.toml").write_text('participant = "P01"\n[recordings.canonical]\nvideo = "c.mp4"\n')
    assert main(["segment", "-v", str(session)]) == 2
    out, err = capsys.readouterr()
    assert out == "study: study.toml (found from sessions/real)\n"
    assert err.startswith("error: sessions/real/c.mp4: ") or "c.mp4" in err, err
    # the folder's own study is the one used: a bad one is reported, by its name
    Path("study.toml").write_text('name = "x"\n')
    assert main(["segment", str(session)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("error: study.toml: "), err
    assert main(["segment", "-v", str(session), "--study", str(default_study_path())]) == 2
    assert capsys.readouterr().out == f"study: {default_study_path()} (--study)\n"


def test_init_makes_a_study_folder_that_validates(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "empty").mkdir()
    for folder in (tmp_path / "new" / "lab", tmp_path / "empty"):
        assert main(["init", str(folder)]) == 0
        assert sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()) == [
            "README.md", "sessions/example/session.toml", "study.toml"]
        study = load_study(folder / "study.toml")
        assert study.name == load_study(default_study_path()).name
        assert (folder / "sessions" / "example" / "session.toml").read_bytes() == (
            ROOT / "sessions" / "example" / "session.toml").read_bytes()
    assert "study folder made" in capsys.readouterr().out
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left


def test_init_refuses_a_folder_that_is_not_empty(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "lab"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    assert main(["init", str(folder)]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {folder}: not empty (init makes a new study folder: give a new or empty folder)\n"
    assert os.listdir(folder) == ["notes.txt"] and (folder / "notes.txt").read_text() == "mine"
    assert main(["init", str(folder / "notes.txt")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
