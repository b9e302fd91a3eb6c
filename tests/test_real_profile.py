"""The simulator's `real` profile: each effect alone (idle hand, knock, shadow, blur, lens),
and what it leaves alone (a render without effects draws what it drew before they existed)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.detect.search import SafeDetector
from pipeline.model.rig import PlaceSignature, Rig
from pipeline.model.session import load_session
from pipeline.model.study import Study
from pipeline.simulate.lens import lens_intrinsics
from pipeline.simulate.render import EFFECTS, PROFILES, RenderSettings, effects_of, prepare_scene

CANONICAL = [0, 1, 2, 3, 4, 5]
HD = RenderSettings(width=1280, height=720, fps=10.0)  # tags must be detectable in single frames


def _scene(rig: Rig, settings: RenderSettings, seed: int = 3, sequence: list[int] = CANONICAL):
    return prepare_scene(rig, "canonical", sequence, rng=np.random.default_rng(seed), settings=settings)


def _at(scene, t: float) -> tuple[int, float]:
    """The first kept frame at or after t: (index, time)."""
    times = scene.frames[1]
    i = int(np.searchsorted(times, t - 1e-9))
    return i, float(times[i])


def _frame(scene, t: float) -> np.ndarray:
    return scene.render(*_at(scene, t))


@pytest.fixture(scope="module")
def detector():
    return SafeDetector(families="tag36h11")


def _tags(detector, bgr: np.ndarray) -> dict[int, np.ndarray]:
    gray = np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    return {d.tag_id: np.asarray(d.center) for d in detector.detect(gray)}


def test_real_profile_has_every_effect_and_others_none(rig: Rig) -> None:
    assert effects_of(RenderSettings(profile="real")) == set(EFFECTS)
    assert effects_of(RenderSettings(profile="default")) == set()
    assert effects_of(RenderSettings(profile="hard")) == set()
    assert effects_of(RenderSettings(profile="real", effects=("knock",))) == {"knock"}
    with pytest.raises(ValueError, match="unknown effect"):
        effects_of(RenderSettings(effects=("fog",)))
    with pytest.raises(ValueError, match="intrinsics"):  # a lens must be told to the manifest
        _scene(rig, RenderSettings(effects=("lens",)))
    assert "real" in PROFILES


def test_effects_draw_after_everything_else(rig: Rig) -> None:
    """The draw order of a render without effects is untouched: with one effect, the plan,
    camera, light, noise and frame times are those of the same seed without it, and every
    frame outside the effect's seconds is byte-identical."""
    small = RenderSettings(width=320, height=240, fps=10.0)
    plain = _scene(rig, small)
    shadowed = _scene(rig, RenderSettings(width=320, height=240, fps=10.0, effects=("shadow",)))
    assert plain.plan.truth().equals(shadowed.plan.truth())
    np.testing.assert_array_equal(plain.warp, shadowed.warp)
    np.testing.assert_array_equal(plain.background, shadowed.background)
    np.testing.assert_array_equal(plain.frames[1], shadowed.frames[1])
    np.testing.assert_array_equal(plain.noise_pick, shadowed.noise_pick)
    shadow = shadowed.rig_effects.shadows[0]
    for t in (0.5, shadow.t0 - 0.5, shadow.t1 + 0.5):
        np.testing.assert_array_equal(_frame(plain, t), _frame(shadowed, t))
    assert not np.array_equal(_frame(plain, (shadow.t0 + shadow.t1) / 2),
                              _frame(shadowed, (shadow.t0 + shadow.t1) / 2))
    none = _scene(rig, RenderSettings(width=320, height=240, fps=10.0, effects=()))
    np.testing.assert_array_equal(_frame(plain, 9.0), _frame(none, 9.0))


def test_the_idle_hand_hides_the_tags_under_it(rig: Rig, detector) -> None:
    scene = _scene(rig, RenderSettings(width=1280, height=720, fps=10.0, effects=("idle_hand",)))
    plain = _scene(rig, HD)
    plan, hands = scene.plan, scene.rig_effects.idle_hands
    assert len(hands) >= 2
    starts = [e.t0 for e in hands]
    assert all(3.0 <= e.t1 - e.t0 <= 6.0 for e in hands)
    assert all(10.0 <= b - a <= 28.0 for a, b in zip(starts, starts[1:], strict=False))
    fixed = {o.id for o in plan.task.fixed}
    placed = {int(s.objects): s.t_end for s in plan.steps
              if isinstance(plan.task.signature(s.action_id), PlaceSignature)}
    assert any(e.tag in fixed for e in hands)
    # over a part placed moments before (its place step ended 0.3-1.2 s earlier)
    assert any(e.tag in placed and 0.3 <= e.t0 - placed[e.tag] <= 1.2 for e in hands)
    for event in hands:
        for t in np.linspace(event.t0 + 0.1, event.t1 - 0.1, 3):
            assert event.tag not in _tags(detector, _frame(scene, t)), (event, t)
        # the same moment without the idle hand shows the tag (unless the working hand is there)
        t = (event.t0 + event.t1) / 2
        if plan.holding(t) is None:
            assert event.tag in _tags(detector, _frame(plain, t)), (event, t)
    # between its visits the hand is gone: the tags are seen again
    after = hands[0].t1 + 0.3
    if plan.holding(after) is None:
        assert hands[0].tag in _tags(detector, _frame(scene, after))


def test_the_knock_moves_the_corner_tags_once_for_good(rig: Rig, detector) -> None:
    camera = lens_intrinsics(rig, 1280, 720, -0.25, 0.02)
    scene = _scene(rig, RenderSettings(width=1280, height=720, fps=10.0, camera=camera,
                                       effects=("lens", "knock")))
    knock = scene.rig_effects.knock
    assert knock is not None and 2.0 <= abs(knock.turn_deg) <= 3.0
    assert 0.02 * 1280 <= float(np.hypot(*knock.shift_px)) <= 0.03 * 1280 + 1e-6
    assert 0.3 * scene.plan.duration <= knock.t <= 0.7 * scene.plan.duration
    corners = rig.corner_ids
    centres = np.array([c.center for c in rig.corners])
    seen = {}
    for t in (1.0, knock.t - 1.0, knock.t + 0.2, knock.t + 3.0, scene.plan.duration - 0.5):
        found = _tags(detector, _frame(scene, t))
        assert set(corners) <= set(found), t
        seen[t] = np.array([found[c] for c in corners])
    before, after = list(seen.values())[:2], list(seen.values())[2:]
    # still before, still after, and every corner moved by more than detect's bump threshold
    assert all(np.abs(b - before[0]).max() < 1.0 for b in before)
    assert all(np.abs(a - after[0]).max() < 1.0 for a in after)
    assert np.hypot(*(after[0] - before[0]).T).min() > 6.0
    # through the lens, before and after: the maps are rebuilt for the knocked pose
    np.testing.assert_allclose(before[0], scene.image_points(centres), atol=1.5)
    np.testing.assert_allclose(after[0], scene.image_points(centres, knock), atol=1.5)


def test_the_shadow_darkens_a_third_of_the_table(rig: Rig) -> None:
    settings = RenderSettings(width=640, height=360, fps=10.0)
    plain = _scene(rig, settings)
    scene = _scene(rig, RenderSettings(width=640, height=360, fps=10.0, effects=("shadow",)))
    shadow = scene.rig_effects.shadows[0]
    width = rig.table_size_cm[0]
    assert abs((shadow.x1 - shadow.x0) - width / 3) < 1e-9 and 2.5 <= shadow.t1 - shadow.t0 <= 5.0
    t = (shadow.t0 + shadow.t1) / 2
    dark = _frame(scene, t).astype(float).mean(axis=2)
    light = _frame(plain, t).astype(float).mean(axis=2)
    # table cm of every pixel (no lens: the inverse homography)
    ys, xs = np.mgrid[0:360, 0:640]
    p = np.column_stack([xs.ravel(), ys.ravel(), np.ones(xs.size)]) @ np.linalg.inv(scene.world_to_image).T
    tx, ty = (p[:, 0] / p[:, 2]).reshape(360, 640), (p[:, 1] / p[:, 2]).reshape(360, 640)
    on_table = (ty > 8) & (ty < 72)
    inside = on_table & (tx > shadow.x0 + 6) & (tx < shadow.x1 - 6)
    outside = on_table & ((tx < shadow.x0 - 14) | (tx > shadow.x1 + 14))
    ratio = np.median(dark[inside] / np.maximum(light[inside], 1))
    assert abs(ratio - (1 - shadow.depth)) < 0.05, (ratio, shadow.depth)
    assert np.abs(dark[outside] - light[outside]).max() <= 1.0
    # a few seconds: gone after it ends
    np.testing.assert_array_equal(_frame(scene, shadow.t1 + 0.2), _frame(plain, shadow.t1 + 0.2))


def test_blur_only_on_what_moves(rig: Rig) -> None:
    settings = RenderSettings(width=640, height=360, fps=10.0)
    plain = _scene(rig, settings)
    blurred = _scene(rig, RenderSettings(width=640, height=360, fps=10.0, effects=("blur",)))
    # nothing moves before the first reach: identical
    np.testing.assert_array_equal(_frame(plain, 0.5), _frame(blurred, 0.5))
    step = plain.plan.steps[0]  # carrying the first part: the hand at speed
    i, t = _at(plain, (step.t_start + step.t_end) / 2)
    a, b = plain.render(i, t), blurred.render(i, t)
    changed = np.any(a != b, axis=2)
    assert changed.sum() > 200  # a longer smear than the default half-frame shutter's
    hand = plain.image_points(plain._poses[-1][0][i][None, :])[0]
    ys, xs = np.nonzero(changed)
    # only around the moving hand and what it carries (its blur window: 13 cm + the smear)
    px_per_cm = np.linalg.norm(plain.image_points(np.array([[60.0, 40.0], [61.0, 40.0]])) @ [1, -1])
    assert np.hypot(xs - hand[0], ys - hand[1]).max() < 30 * px_per_cm


def test_simulate_session_real_profile_and_effects(study: Study, tmp_path: Path, capsys) -> None:
    common = ["--width", "320", "--height", "240", "--fps", "2",
              "--study", str(study.source)]
    out = tmp_path / "s"
    assert main(["simulate", "session", "--out", str(out), "--profile", "real", *common]) == 0
    session = load_session(out / "session.toml", study)
    assert session.simulated.profile == "real" and session.simulated.effects is None
    # the real profile's lens: its intrinsics in [camera], for detect to undistort with
    assert session.camera is not None and -0.3 <= session.camera.distortion[0] <= -0.15
    one = tmp_path / "one"
    assert main(["simulate", "session", "--out", str(one), "--effects", "idle_hand,knock", *common]) == 0
    session = load_session(one / "session.toml", study)
    assert session.simulated.effects == ("idle_hand", "knock") and session.camera is None
    capsys.readouterr()
    assert main(["simulate", "session", "--out", str(tmp_path / "bad"), "--effects", "fog"]) == 2
    assert "unknown effect 'fog'" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
