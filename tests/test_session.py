"""Session manifests: the minimal form, options, and errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.model.errors import InputError
from pipeline.model.session import load_session

MINIMAL = """participant = "P04"
[recordings.canonical]
video = "canonical.mp4"
[recordings.actual]
video = "actual.mp4"
"""


def write(folder: Path, text: str, files: tuple[str, ...] = ("canonical.mp4", "actual.mp4")) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name in files:
        (folder / name).write_bytes(b"")
    (folder / "session.toml").write_text(text)
    return folder


def test_minimal_manifest(study, tmp_path):
    session = load_session(write(tmp_path / "s", MINIMAL), study)
    assert session.participant == "P04"
    assert session.recordings["actual"].video == tmp_path / "s" / "actual.mp4"
    assert session.recordings["canonical"].start_time_ns is None  # not given: ingest takes the video's
    assert session.questionnaire is None and session.camera is None


def test_options(study, tmp_path):
    text = ('participant = "P05"\nquestionnaire = "../export.csv"\n'
            '[recordings.canonical]\nvideo = "frames"\nfps = 25\n'
            "start_time = 2021-08-23T15:20:00Z\n"
            '[recordings.actual]\ndemonstration = "actual.csv"\n'
            'start_time = "2021-08-23T16:00:00.5+01:00"\n'
            "[camera]\nfx = 900.0\nfy = 900.0\ncx = 640.0\ncy = 360.0\ndistortion = [0.1, 0.0]\n")
    (tmp_path / "export.csv").write_text("")
    (tmp_path / "s" / "frames").mkdir(parents=True)
    session = load_session(write(tmp_path / "s", text, ("actual.csv",)), study)
    canonical, actual = session.recordings["canonical"], session.recordings["actual"]
    assert canonical.fps == 25 and canonical.start_time_ns == 1629732000 * 10**9
    assert actual.video is None and actual.demonstration.name == "actual.csv"
    assert actual.start_time_ns == (1629730800 * 10**9) + 500_000_000
    assert session.camera.distortion == (0.1, 0.0)
    assert session.questionnaire == tmp_path / "s" / ".." / "export.csv"


@pytest.mark.parametrize("text, where, message", [
    (MINIMAL.replace('participant = "P04"', 'participant = "P 04"'), "participant",
     "'P 04': expected letters, digits"),
    (MINIMAL.replace("[recordings.actual]", "[recordings.airplane]"), "recordings.airplane",
     "unknown task 'airplane'"),
    (MINIMAL.replace('video = "actual.mp4"', 'video = "actual.mp4"\ndemonstration = "a.csv"'),
     "recordings.actual", "valid under each of"),
    (MINIMAL.replace('video = "actual.mp4"', 'video = "actual.mp4"\nstart_time = "noon"'),
     "recordings.actual.start_time", "expected an RFC 3339 time"),
    (MINIMAL.replace('video = "actual.mp4"', 'video = "missing.mp4"'), "recordings.actual.video",
     "file not found"),
    (MINIMAL + "[camera]\nfx = 1.0\n", "camera", "required property"),
    ("colour = true\n" + MINIMAL, "(top level)", "colour"),
])
def test_errors_name_the_key(study, tmp_path, text, where, message):
    with pytest.raises(InputError) as err:
        load_session(write(tmp_path / "s", text), study)
    assert err.value.where == where and message in err.value.message
    assert err.value.file.endswith("session.toml")


def test_bundled_example_manifest_is_valid(study):
    root = Path(__file__).resolve().parents[1] / "sessions" / "example"
    session = load_session(root, study, check_files=False)
    assert session.simulated is not None and set(session.recordings) == {"canonical", "actual"}


def test_written_manifests_survive_quotes_and_backslashes(tmp_path: Path) -> None:
    """TOML the pipeline writes goes through tomli-w: a path with `"` or `\\` stays a path."""
    import tomllib

    from pipeline.accuracy import session_manifest

    folder = tmp_path / 'lab "A"\\2024'
    folder.mkdir()
    export = folder / 'survey "final".csv'
    manifest = session_manifest(folder, "P07", ["canonical", "actual"], questionnaire=export)
    document = tomllib.loads(manifest.read_text())
    assert document["questionnaire"] == str(export.resolve())
    assert document["recordings"] == {"canonical": {"video": "canonical.mp4"},
                                      "actual": {"video": "actual.mp4"}}
