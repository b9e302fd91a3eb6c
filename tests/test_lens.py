"""A wide lens: the simulator renders its barrel distortion and writes its intrinsics to the
manifest's [camera]; detect undistorts the tag positions with them before the homography and
the table coordinates, reports the corner-tag error both ways in detect.json, and keeps the
detected image pixels in the MCAP and the review's outlines."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pupil_apriltags
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from pipeline.cli import main
from pipeline.detect import detect_chunk, merge_chunks, plan_chunks
from pipeline.detect.homography import undistort
from pipeline.io.layout import ANNOTATIONS_TOPIC, DETECTIONS_TOPIC
from pipeline.jobs import detect_session, ingest_session
from pipeline.model.errors import InputError
from pipeline.model.session import Intrinsics, Simulated, load_session
from pipeline.model.study import Study
from pipeline.simulate.lens import distort_normalized
from pipeline.simulate.session import render_session
from pipeline.simulate.study import simulate_participant, synthetic_participant_rng


@pytest.fixture(scope="module")
def lens_session(study: Study, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The canonical task of P01 through a wide lens, 640x360 at 10 fps, ingested and detected."""
    folder = tmp_path_factory.mktemp("lens") / "P01"
    person = simulate_participant(study, 1, synthetic_participant_rng(0, 1))
    person = type(person)(person.participant, person.number, person.weights, person.ratings,
                          {"canonical": person.sequences["canonical"]})
    render_session(study, folder, person,
                   simulated=Simulated(seed=0, user_id=1, width=640, height=360, fps=10.0, lens="wide"))
    session = load_session(folder, study)
    assert [o.status for o in ingest_session(session, folder / "out")] == ["written"]
    assert [o.status for o in detect_session(study, session, folder / "out", workers=1)] == ["written"]
    return folder


def test_the_lens_writes_its_intrinsics_to_the_manifest(lens_session: Path, study: Study) -> None:
    camera = load_session(lens_session, study).camera
    assert camera is not None and camera.fx == camera.fy
    assert -0.3 <= camera.distortion[0] <= -0.15 and 0 <= camera.distortion[1] <= 0.04
    assert (camera.cx, camera.cy) == (319.5, 179.5)


def test_undistortion_brings_the_corner_tags_closer_to_the_rig(lens_session: Path) -> None:
    """detect.json: the corner-tag points in table cm, through the homography of the
    undistorted points and through the one of the points as detected."""
    quality = json.loads((lens_session / "out" / "P01" / "canonical.detect.json").read_text())["homography"]
    assert quality["undistorted"] is True
    assert quality["reprojection_error_cm"] < 0.5 * quality["reprojection_error_cm_without_undistortion"]
    assert quality["reprojection_error_cm"] < 0.1


def test_table_coordinates_are_closer_to_the_truth_with_the_intrinsics(lens_session: Path,
                                                                       study: Study) -> None:
    """The fixed parts sit at their rig positions: their table coordinates, with the camera and
    (the same detections merged without it) as detect did before it knew of lenses."""
    mcap = lens_session / "out" / "P01" / "canonical.mcap"
    camera = load_session(lens_session, study).camera
    specs = plan_chunks(mcap, chunk_s=study.detector.chunk_s)  # as detect cut them
    chunks = [detect_chunk(mcap, spec, study, task="canonical") for spec in specs]
    fixed = {o.id: o.position for o in study.require_rig().for_task("canonical").fixed}

    def error_cm(with_camera: Intrinsics | None) -> float:
        result = merge_chunks(mcap, chunks, study, task="canonical", participant="P01", camera=with_camera)
        df = result.detections
        df = df[df.accepted & df.tag_id.isin(list(fixed))]
        where = df.groupby("tag_id")[["table_x_cm", "table_y_cm"]].median()
        return max(float(np.hypot(*(where.loc[t].to_numpy() - fixed[t]))) for t in where.index)

    with_lens, without = error_cm(camera), error_cm(None)
    assert with_lens < 0.5 and with_lens < 0.5 * without, (with_lens, without)
    parquet = pd.read_parquet(lens_session / "out" / "P01" / "canonical.detections.parquet")
    merged = merge_chunks(mcap, chunks, study, task="canonical", participant="P01", camera=camera).detections
    assert np.allclose(parquet.table_x_cm, merged.table_x_cm, equal_nan=True)  # detect used the camera


def test_the_mcap_keeps_the_detected_pixels_and_table_cm_of_the_undistorted(lens_session: Path,
                                                                            study: Study) -> None:
    out = lens_session / "out" / "P01"
    camera = load_session(lens_session, study).camera
    parquet = pd.read_parquet(out / "canonical.detections.parquet")
    first = parquet[parquet.frame == parquet.frame.min()].set_index("tag_id")
    with (out / "canonical.mcap").open("rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        message = next(json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=[DETECTIONS_TOPIC]))
        outlines = next(d for *_, d in reader.iter_decoded_messages(topics=[ANNOTATIONS_TOPIC]))
    assert message["frame"] == parquet.frame.min()
    moved = 0.0
    for det, outline in zip(message["detections"], outlines.points, strict=True):
        row = first.loc[det["id"]]
        raw = np.asarray(row.corners).reshape(4, 2)
        assert np.allclose(det["corners"], raw, atol=1e-3)       # image pixels, as detected
        assert np.allclose([[p.x, p.y] for p in outline.points], raw, atol=1e-3)  # the review draws them
        assert np.allclose(det["table_cm"], [row.table_x_cm, row.table_y_cm])
        moved = max(moved, float(np.abs(undistort(raw, camera) - raw).max()))
    assert moved > 5  # the corner tags' pixels, far from where undistortion puts them
    # ... and the pixels are the video's: the tags where a detector finds them in the frame
    with av.open(str(lens_session / "canonical.mp4")) as container:
        gray = next(container.decode(video=0)).to_ndarray(format="gray")
    found = {d.tag_id: d.center for d in pupil_apriltags.Detector(families="tag36h11").detect(gray)}
    corner_tags = [t for t in (0, 1, 2, 3) if t in found and t in first.index]
    assert len(corner_tags) >= 3
    for tag in corner_tags:
        assert np.hypot(*(found[tag] - first.loc[tag, ["cx", "cy"]].to_numpy(float))) < 0.5


def test_undistort_inverts_the_lens() -> None:
    camera = Intrinsics(900.0, 900.0, 639.5, 359.5, (-0.3, 0.04, 0.0, 0.0, 0.0))  # a wide 720p webcam
    ideal = np.random.default_rng(0).uniform([0, 0], [1280, 720], size=(200, 2))
    k = np.array([[900.0, 0, 639.5], [0, 900.0, 359.5]])
    normalized = (ideal - [639.5, 359.5]) / 900.0
    seen = distort_normalized(normalized, camera.distortion) @ k[:, :2].T + k[:, 2]
    assert np.abs(undistort(seen, camera) - ideal).max() < 1e-3
    assert np.array_equal(undistort(seen, None), seen)


def test_coefficients_a_manifest_leaves_out_are_zero() -> None:
    pts = np.array([[10.0, 20.0], [1200.0, 700.0]])
    short = Intrinsics(900.0, 900.0, 639.5, 359.5, (-0.2, 0.03))
    full = Intrinsics(900.0, 900.0, 639.5, 359.5, (-0.2, 0.03, 0.0, 0.0, 0.0))
    assert np.allclose(undistort(pts, short), undistort(pts, full))
    assert np.abs(undistort(pts, short) - pts).max() > 10


def test_a_distortion_model_detect_cannot_undistort_with_is_refused(study: Study, tmp_path: Path) -> None:
    (tmp_path / "session.toml").write_text(
        'participant = "P01"\n[recordings.canonical]\nvideo = "c.mp4"\n[camera]\nfx = 900.0\n'
        'fy = 900.0\ncx = 640.0\ncy = 360.0\ndistortion = [0.1, 0.0, 0.0, 0.0]\n'
        'distortion_model = "equidistant"\n')
    with pytest.raises(InputError) as err:
        load_session(tmp_path, study, check_files=False)
    assert err.value.where == "camera.distortion_model" and "plumb_bob" in err.value.message


def test_simulate_session_lens_option(study: Study, tmp_path: Path) -> None:
    out = tmp_path / "wide"
    assert main(["simulate", "session", "--out", str(out), "--lens", "wide", "--width", "320",
                 "--height", "240", "--fps", "2", "--study", str(study.source)]) == 0
    manifest = tomllib.loads((out / "session.toml").read_text())
    assert manifest["simulated"]["lens"] == "wide"
    assert set(manifest["camera"]) == {"fx", "fy", "cx", "cy", "distortion"}
    assert load_session(out, study).camera.distortion[0] < -0.1
