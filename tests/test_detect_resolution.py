"""Detect at 4K: the quad search decimates with the frame's size, detections hold."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from pipeline.detect.chunks import known_tags, tag_search
from pipeline.detect.search import ALIGN, FrameDetections, resolution_scale
from pipeline.model.detector import DetectorConfig
from pipeline.model.rig import Rig
from pipeline.model.study import Study
from pipeline.simulate.render import RenderSettings, prepare_scene

FRAMES = 12  # a full-frame pass, then passes over the tracked tags' crops (and one more full)
ALL_POINTS = slice(0, 10)  # centre and the four corners, x y each


@pytest.mark.parametrize(("shape", "scale"), [((360, 640), 1), ((720, 1280), 1), ((1080, 1920), 1),
                                              ((1440, 2560), 1), ((2160, 3840), 2), ((3240, 5760), 3),
                                              ((3840, 2160), 2)])
def test_resolution_scale(shape: tuple[int, int], scale: int) -> None:
    assert resolution_scale(shape) == scale


def test_the_search_scales_only_from_2160_lines_and_can_be_turned_off(study: Study) -> None:
    wanted = frozenset(range(40))
    config = DetectorConfig()
    hd, uhd = tag_search(config, wanted, (1080, 1920)), tag_search(config, wanted, (2160, 3840))
    assert hd.align == ALIGN and uhd.align == 2 * ALIGN
    assert hd.full.params["quad_decimate"] == config.quad_decimate
    assert uhd.full.params["quad_decimate"] == uhd.roi.params["quad_decimate"] == 2 * config.quad_decimate
    off = tag_search(replace(config, scale_with_resolution=False), wanted, (2160, 3840))
    assert off.align == ALIGN and off.full.params["quad_decimate"] == config.quad_decimate


def _by_tag(found: FrameDetections) -> dict[int, np.ndarray]:
    return {int(t): found.values[k] for k, t in enumerate(found.ids)}


def test_a_4k_recording_finds_the_same_tags_as_the_unscaled_search(rig: Rig, study: Study) -> None:
    """Rendered 4K60 frames (a part carried, the rest at rest): the scaled search (quad search
    decimated 4x, crops on a 16 px grid) finds every tag the unscaled one finds, in every frame,
    full pass and crop passes alike, at the same place: corners refined and decoded on the
    full-resolution image either way, 95 % within 0.3 px, none more than 2 px apart (the carried,
    blurred part's; 2 px at 4K is 0.07 cm on the table)."""
    corners, task_tags = known_tags(study, "actual")
    wanted = frozenset(corners | task_tags)
    scene = prepare_scene(rig, "actual", [0], rng=np.random.default_rng(2),
                          settings=RenderSettings(3840, 2160, 60.0))
    config = DetectorConfig()
    scaled = tag_search(config, wanted, (2160, 3840))
    plain = tag_search(replace(config, scale_with_resolution=False), wanted, (2160, 3840))
    start = 150  # the first step's part is on its way: one tag moves
    gaps = []
    for i in range(start, start + FRAMES):
        gray = cv2.cvtColor(scene.render(i, i / 60.0), cv2.COLOR_BGR2GRAY)
        fast, slow = _by_tag(scaled.detect(gray, i)), _by_tag(plain.detect(gray, i))
        assert set(fast) == set(slow), i
        gaps += [np.abs(fast[tag][ALL_POINTS] - values[ALL_POINTS]).max() for tag, values in slow.items()]
    assert (scaled.stats.full_passes, scaled.stats.roi_passes) == (plain.stats.full_passes,
                                                                   plain.stats.roi_passes)
    assert scaled.stats.roi_passes >= FRAMES // 2  # the crop passes were tried too
    assert len(gaps) >= FRAMES * (len(corners) + 10)  # the corners and most of the parts, every frame
    assert np.quantile(gaps, 0.95) < 0.3 and max(gaps) < 2.0
