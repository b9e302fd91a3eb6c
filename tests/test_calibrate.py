"""`pipeline calibrate`: intrinsics recovered from a rendered ChArUco board recording whose
camera (barrel distortion included) is known; the [camera] table it writes loads in a manifest."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.model.session import Intrinsics, load_session
from pipeline.model.study import Study
from pipeline.simulate.lens import render_board_video

# a wide webcam at 640x480: k1 in the simulator's -0.15..-0.3, small k2
CAMERA = Intrinsics(fx=520.0, fy=516.0, cx=322.0, cy=238.0, distortion=(-0.24, 0.03, 0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def board_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("board") / "board.mp4"
    render_board_video(path, camera=CAMERA, width=640, height=480, rng=np.random.default_rng(3), views=15)
    return path


def test_calibrate_recovers_the_intrinsics_of_a_rendered_board(board_video: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "camera.toml"
    assert main(["calibrate", str(board_video), "--out", str(out)]) == 0
    printed = " ".join(capsys.readouterr().out.split())
    camera = tomllib.loads(out.read_text())["camera"]
    assert abs(camera["fx"] / CAMERA.fx - 1) < 0.02 and abs(camera["fy"] / CAMERA.fy - 1) < 0.02
    assert abs(camera["cx"] - CAMERA.cx) < 8 and abs(camera["cy"] - CAMERA.cy) < 8
    assert len(camera["distortion"]) == 5 and abs(camera["distortion"][0] - CAMERA.distortion[0]) < 0.03
    rms = float(printed.split("reprojection error ")[1].split(" px")[0])
    assert 0 < rms < 0.5, printed
    assert f"reprojection error {rms:.3f} px" in out.read_text()   # and the file says where it came from


def test_the_written_table_is_a_session_manifests_camera(board_video: Path, tmp_path: Path,
                                                         study: Study) -> None:
    out = tmp_path / "camera.toml"
    assert main(["calibrate", str(board_video), "--out", str(out)]) == 0
    session = tmp_path / "P01"
    session.mkdir()
    (session / "canonical.mp4").write_bytes(b"")
    (session / "session.toml").write_text('participant = "P01"\n[recordings.canonical]\n'
                                          'video = "canonical.mp4"\n\n' + out.read_text())
    camera = load_session(session, study).camera
    assert camera is not None and len(camera.distortion) == 5
    assert abs(camera.fx / CAMERA.fx - 1) < 0.02


def test_calibrate_replaces_an_existing_file_only_with_force(board_video: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "camera.toml"
    out.write_text("mine\n")
    assert main(["calibrate", str(board_video), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {out}: exists: choose another --out, or --force to replace it\n"
    assert out.read_text() == "mine\n"
    assert main(["calibrate", str(board_video), "--out", str(out), "--force"]) == 0
    assert "[camera]" in out.read_text()


def test_the_board_options_reach_the_detector(board_video: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """The same recording read as another board finds nothing: exit 2, one line, no file."""
    out = tmp_path / "camera.toml"
    assert main(["calibrate", str(board_video), "--out", str(out), "--squares-x", "6",
                 "--dictionary", "DICT_5X5_100"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {board_video}: the ChArUco board (6x7 squares of 40 mm, 20 mm markers, "
                          "DICT_5X5_100) was found in 0 of 15 frames") and err.count("\n") == 1
    assert not out.exists()
