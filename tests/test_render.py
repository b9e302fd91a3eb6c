"""The overhead-video simulator: determinism, truth vs track, detectability, hard profile."""

from __future__ import annotations

import hashlib
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pupil_apriltags
import pytest

from pipeline.detect.search import SafeDetector
from pipeline.model.rig import PlaceSignature, Rig
from pipeline.simulate.render import RenderSettings, render_recording
from pipeline.simulate.scene import plan_recording

CANONICAL = [0, 1, 2, 3, 4, 5]
SMALL = RenderSettings(width=320, height=240, fps=25.0)


def _frames(path: Path) -> tuple[list[int], list[float]]:
    """PTS (stream time base) and times (s) of every decoded frame."""
    pts, times = [], []
    with av.open(str(path)) as container:
        for frame in container.decode(video=0):
            pts.append(frame.pts)
            times.append(float(frame.time))
    return pts, times


def _images_at(path: Path, wanted: list[float]) -> list[np.ndarray]:
    """Grey images of the first frames at or after each of `wanted` (s); -1 = last frame."""
    out: dict[float, np.ndarray] = {}
    last = None
    with av.open(str(path)) as container:
        for frame in container.decode(video=0):
            last = np.array(frame.to_ndarray(format="gray"), copy=True)
            for t in wanted:
                if t >= 0 and t not in out and float(frame.time) >= t:
                    out[t] = last
    assert last is not None
    return [last if t < 0 else out[t] for t in wanted]


@pytest.fixture(scope="module")
def canonical(rig: Rig, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, pd.DataFrame]:
    out = tmp_path_factory.mktemp("render") / "canonical.mp4"
    settings = RenderSettings(width=640, height=360)
    truth = render_recording(rig, "canonical", CANONICAL, out_video=out, rng=np.random.default_rng(11),
                             settings=settings)
    return out, truth


@pytest.fixture(scope="module")
def hd(rig: Rig, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, pd.DataFrame]:
    """A one-step recording at 1280x720, the resolution tags must be detectable at."""
    out = tmp_path_factory.mktemp("render") / "hd.mp4"
    truth = render_recording(rig, "canonical", [0], out_video=out, rng=np.random.default_rng(4))
    return out, truth


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_deterministic_by_seed(rig: Rig, tmp_path: Path) -> None:
    paths = [tmp_path / f"{name}.mp4" for name in ("a", "b", "c")]
    truths = [render_recording(rig, "canonical", [1], out_video=path, rng=np.random.default_rng(seed),
                               settings=SMALL)
              for path, seed in zip(paths, (5, 5, 6), strict=True)]
    assert _sha(paths[0]) == _sha(paths[1])
    pd.testing.assert_frame_equal(truths[0], truths[1])
    assert _sha(paths[0]) != _sha(paths[2])
    assert not truths[0].equals(truths[2])
    assert not list(tmp_path.glob(".*"))  # no temp file left behind


def test_truth_rows_are_ordered_and_inside_the_video(canonical: tuple[Path, pd.DataFrame]
                                                     ) -> None:
    path, truth = canonical
    assert list(truth.columns) == ["step", "action_id", "t_start", "t_end", "objects"]
    assert truth["step"].tolist() == list(range(len(CANONICAL)))
    assert truth["action_id"].tolist() == CANONICAL
    assert (truth["t_start"] < truth["t_end"]).all()
    assert (truth["t_start"].iloc[1:].to_numpy() >= truth["t_end"].iloc[:-1].to_numpy()).all()
    _, times = _frames(path)
    assert truth["t_start"].min() > 0 and truth["t_end"].max() < times[-1]
    assert truth["objects"].tolist() == ["12", "13", "14", "16@12", "16@13", "15"]


def test_truth_matches_the_object_track(rig: Rig, canonical: tuple[Path, pd.DataFrame]) -> None:
    _, truth = canonical
    plan = plan_recording(rig, "canonical", CANONICAL, rng=np.random.default_rng(11))
    pd.testing.assert_frame_equal(plan.truth(), truth)
    th, task = rig.thresholds, rig.tasks["canonical"]
    for row in truth.itertuples():
        signature = task.signature(row.action_id)
        if isinstance(signature, PlaceSignature):
            _check_place(plan, row, signature, rig)
        else:
            tool, target = (int(v) for v in row.objects.split("@"))
            t = np.arange(row.t_start, row.t_end, 0.01)
            target_xy = plan.pose(target, t)[0]
            assert np.ptp(target_xy, axis=0).max() == 0  # the target does not move
            gap = np.hypot(*(plan.pose(tool, t)[0] - target_xy).T)
            # truth times are rounded to 1 ms: at hand speeds that is < 0.1 cm of travel
            assert gap.max() < th.tool_radius_cm + 0.1
            assert row.t_end - row.t_start >= th.tool_dwell_s
            outside = plan.pose(tool, np.array([row.t_start - 0.05, row.t_end + 0.05]))[0]
            assert (np.hypot(*(outside - target_xy[:2]).T) >= th.tool_radius_cm).all()


def _check_place(plan, row, signature: PlaceSignature, rig: Rig) -> None:  # noqa: ANN001
    th, tag = rig.thresholds, int(row.objects)
    assert tag in signature.objects
    before = plan.pose(tag, np.array([0.0, row.t_start - 0.01, row.t_start + 0.2]))[0]
    assert rig.zone_of(*before[0]) == "storage"
    assert np.allclose(before[0], before[1]) and not np.allclose(before[1], before[2])
    # frame-rate speeds: still for >= 1 s from t_end on, moving just before it
    t = np.arange(row.t_end - 0.3, row.t_end + th.still_min_s, 1 / 30)
    xy = plan.pose(tag, t)[0]
    speed = np.hypot(*np.diff(xy, axis=0).T) * 30
    after = t[1:] > row.t_end + 1 / 30
    assert (speed[after] < th.still_speed_cm_s).all()
    assert speed[t[1:] < row.t_end - 0.1].max() > th.still_speed_cm_s
    rest = xy[-1]
    anchor = plan.pose(signature.anchor, np.array([row.t_end]))[0][0]
    assert rig.zone_of(*rest) == "workbench"
    assert np.hypot(*(rest - anchor)) <= th.place_radius_cm


@pytest.fixture(scope="module")
def detector() -> pupil_apriltags.Detector:
    return SafeDetector(families="tag36h11")  # pupil-apriltags' own destructor corrupts the heap


def _ids(detector: pupil_apriltags.Detector, image: np.ndarray) -> set[int]:
    return {d.tag_id for d in detector.detect(np.ascontiguousarray(image))}


def test_tags_detectable_at_rest_and_hidden_while_carried(
        rig: Rig, hd: tuple[Path, pd.DataFrame], detector: pupil_apriltags.Detector) -> None:
    path, truth = hd
    corners = set(rig.corner_ids)
    objects = set(rig.tasks["canonical"].tag_ids)
    row = truth.iloc[0]
    carried = list(np.linspace(row.t_start + 0.2, row.t_end - 0.2, 3))
    still, *moving, last = _images_at(path, [0.5, *carried, -1])
    assert _ids(detector, still) == corners | objects  # all at rest, nothing occluded, no stray ids
    for image in moving:
        seen = _ids(detector, image)
        assert 12 not in seen  # the carried bolt's tag is under the hand
        assert len(corners & seen) >= 3  # the arm may cover one corner tag on its way
    assert _ids(detector, last) == corners | objects  # placed and at rest: visible again


def test_hard_profile_drops_frames_as_pts_gaps(rig: Rig, tmp_path: Path) -> None:
    out = tmp_path / "hard.mp4"
    settings = RenderSettings(width=320, height=240, fps=30.0, profile="hard")
    truth = render_recording(rig, "canonical", [0, 3], out_video=out, rng=np.random.default_rng(2),
                             settings=settings)
    pts, times = _frames(out)
    (image,) = _images_at(out, [-1])
    with av.open(str(out)) as container:
        stream = container.streams.video[0]
        step = round(1 / (stream.time_base * 30))  # one frame interval in time-base ticks
    gaps = np.diff(pts)
    assert (gaps > 0).all()
    expected = round(times[-1] * 30) + 1
    dropped = 1 - len(pts) / expected
    assert 0.05 < dropped < 0.16
    assert (gaps % step == 0).all() and (gaps > step).sum() > 0
    assert image.shape == (240, 320)
    assert len(truth) == 2


def test_unknown_profile_and_impossible_sequences(rig: Rig, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="profile"):
        render_recording(rig, "canonical", [0], out_video=tmp_path / "x.mp4", rng=rng,
                         settings=RenderSettings(profile="bogus"))
    with pytest.raises(ValueError, match="already placed"):
        plan_recording(rig, "canonical", [0, 0], rng=rng)
    with pytest.raises(ValueError, match="not on the workbench"):
        plan_recording(rig, "actual", [2], rng=rng)
    assert not (tmp_path / "x.mp4").exists()
