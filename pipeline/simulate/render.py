"""Render an overhead camera video of a planned session, plus its ground truth.

Each frame is drawn in a top-down table-plane canvas (a few px/cm) on top of a
pre-rendered static layer (background, corner tags and the objects at rest),
then warped once to the camera view; photometric effects are one fused
`addWeighted`. Only moving things are drawn per frame and only their ROI is
motion-blurred, which keeps rendering + H.264 encoding well above real time.

The pieces: `profiles` (settings, looks, effects), `drawing` (canvas, camera, sprites),
`frames` (the scene drawing frame after frame); here the encoding and the entry points.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pandas as pd
from av.video.frame import PictureType

from pipeline.io.atomic import atomic_path
from pipeline.io.encoder_threads import SLICE_THREADS
from pipeline.model.rig import Rig
from pipeline.simulate.frames import Scene
from pipeline.simulate.profiles import EFFECTS, PROFILES, RenderSettings, check_settings, effects_of
from pipeline.simulate.scene import plan_recording

# the renderer's public face: the settings and profiles are declared in `simulate.profiles`
__all__ = ["EFFECTS", "PROFILES", "RenderSettings", "Scene", "effects_of", "prepare_scene",
           "render_recording"]
DEFAULT_SETTINGS = RenderSettings()


def render_recording(rig: Rig, task_key: str, sequence: Sequence[int], *, out_video: Path,
                     rng: np.random.Generator, settings: RenderSettings = DEFAULT_SETTINGS,
                     progress: Callable[[int, int], None] | None = None) -> pd.DataFrame:
    """Render `sequence` (action ids of `task_key`) to an H.264 .mp4; return the truth.

    Truth columns: step, action_id, t_start, t_end (seconds), objects ("23" for a
    place, "33@24" for a tool on a target). The plan is drawn from `rng` first,
    so `plan_recording(rig, task_key, sequence, <same fresh rng>, hard)` gives
    the exact object tracks behind the video.
    """
    scene = prepare_scene(rig, task_key, sequence, rng=rng, settings=settings)
    with atomic_path(out_video, suffix=Path(out_video).suffix or ".mp4") as tmp:
        _encode(scene, tmp, settings, progress)
    return scene.plan.truth()


def prepare_scene(rig: Rig, task_key: str, sequence: Sequence[int], *, rng: np.random.Generator,
                  settings: RenderSettings = DEFAULT_SETTINGS) -> Scene:
    """What `render_recording` draws from: the plan (`scene.plan`), the effects' schedule
    (`scene.rig_effects`) and each frame (`scene.render(i, t)` of `scene.frames`)."""
    profile = check_settings(settings)
    plan = plan_recording(rig, task_key, sequence, rng=rng, hard=settings.profile == "hard")
    return Scene(rig, plan, settings, profile, rng)


# ------------------------------------------------------------------ encoding

def _encode(scene: Scene, path: Path, settings: RenderSettings,
            progress: Callable[[int, int], None] | None) -> None:
    rate = Fraction(settings.fps).limit_denominator(1001)
    gop = int(math.ceil(settings.fps))
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=rate)
        stream.width, stream.height = settings.width, settings.height
        stream.pix_fmt = "yuv420p"
        stream.codec_context.time_base = 1 / rate
        # the same seed, the same bytes on any machine (io/encoder_threads.py)
        stream.thread_type, stream.thread_count = SLICE_THREADS
        stream.options = {"preset": "ultrafast", "crf": "23", "bf": "0", "g": str(gop),
                          "x264-params": "scenecut=0:bframes=0"}
        index, times = scene.frames
        next_key = 0.0
        # one worker renders frame i+1 while x264 encodes frame i (both release the GIL);
        # frames are still rendered strictly in order, so the output stays deterministic
        with ThreadPoolExecutor(max_workers=1) as pool:
            pending = pool.submit(scene.render_yuv, 0, float(times[0]))
            for done, (k, t) in enumerate(zip(index, times, strict=True)):
                yuv = pending.result()
                if done + 1 < len(index):
                    pending = pool.submit(scene.render_yuv, done + 1, float(times[done + 1]))
                next_key = _encode_one(container, stream, yuv, int(k), float(t), next_key)
                if progress is not None:
                    progress(done + 1, len(index))
        container.mux(stream.encode(None))


def _encode_one(container: av.container.OutputContainer, stream: av.video.stream.VideoStream,
                yuv: np.ndarray, k: int, t: float, next_key: float) -> float:
    """Encode one I420 frame at PTS k (1/fps units); returns the next keyframe time."""
    frame = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
    frame.pts = k  # dropped frames leave PTS gaps
    if t >= next_key - 1e-9:  # a keyframe every second of stream time
        frame.pict_type = PictureType.I
        next_key = math.floor(t) + 1.0
    container.mux(stream.encode(frame))
    return next_key
