"""Benchmark writing one participant's review.rrd: two 1080p30 recordings, ~12 min together.

Sources: one 60 s 1080p30 H.264 clip (textured, moving content, ~6 Mbit/s) is rendered
once with PyAV and looped by remuxing its packets (no re-encode) into a 5 min and a 7 min
recording, then ingested to MCAP. Synthetic detections: 20 tags on every frame, a few of
them rejected. Everything is cached under .bench/review/.

Rows: reading the MCAP video messages alone (the baseline: the least any review must
do), then the whole `write_review` and its size against the video it carries.
Rerun's SDK sends anonymous usage data unless CI is set: run with `CI=1`.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import av
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python bench/bench_review.py`
    sys.path.insert(0, str(ROOT))

from bench.common import print_rows, textured_clip  # noqa: E402
from pipeline.ingest.stage import ingest_recording  # noqa: E402
from pipeline.io.mcap_video import iter_video_messages  # noqa: E402
from pipeline.model.study import Study, load_study  # noqa: E402

CACHE = ROOT / ".bench" / "review"
WIDTH, HEIGHT, FPS, CLIP_SECONDS = 1920, 1080, 30, 60
MINUTES = {"canonical": 5, "actual": 7}
TAGS_PER_FRAME = 20
TARGET_S = 10.0


def loop_clip(clip: Path, path: Path, minutes: int) -> Path:
    """Repeat the clip's packets (each loop starts on its first keyframe) up to `minutes`."""
    if path.exists():
        return path
    tmp = path.with_suffix(".tmp.mp4")
    with av.open(str(clip)) as src, av.open(str(tmp), "w") as out:
        in_stream = src.streams.video[0]
        out_stream = out.add_stream_from_template(in_stream)
        packets = [(bytes(p), p.pts, p.is_keyframe) for p in src.demux(in_stream) if p.size]
        span = (packets[1][1] - packets[0][1]) * len(packets)
        for loop in range(minutes * 60 // CLIP_SECONDS):
            for data, pts, key in packets:
                packet = av.Packet(data)
                packet.pts = packet.dts = pts + loop * span
                packet.time_base = in_stream.time_base
                packet.is_keyframe = key
                packet.stream = out_stream
                out.mux(packet)
    tmp.replace(path)
    return path


def synthetic_detections(mcap: Path, participant: str, task: str) -> pd.DataFrame:
    """TAGS_PER_FRAME moving 40 px tags on every frame; every 10th detection rejected."""
    times = np.array([t for t, _ in iter_video_messages(mcap)], dtype=np.int64)
    n = len(times)
    frame = np.repeat(np.arange(n), TAGS_PER_FRAME)
    tag = np.tile(np.arange(TAGS_PER_FRAME), n)
    cx = 100 + 85 * tag + (frame % 200) * 0.5
    cy = 200 + 30 * (tag % 5) + (frame % 300) * 0.8
    offsets = np.array([[-20, -20], [20, -20], [20, 20], [-20, 20]], dtype=float).reshape(-1)
    corners = np.repeat(np.stack([cx, cy], axis=1), 4, axis=0).reshape(-1, 8) + offsets
    accepted = (np.arange(len(frame)) % 10) != 0
    return pd.DataFrame({
        "participant": participant, "task": task, "frame": frame, "t_ns": times[frame],
        "time": pd.to_datetime(times[frame], unit="ns", utc=True), "tag_id": tag,
        "cx": cx, "cy": cy, "corners": list(corners),
        "decision_margin": 60.0, "hamming": 0, "table_x_cm": None, "table_y_cm": None,
        "accepted": accepted, "reject_reason": np.where(accepted, None, "low_margin"),
    })


def synthetic_actions(study: Study, task: str, participant: str, duration_s: float) -> pd.DataFrame:
    spec = study.tasks[task]
    sequence = [a.id for a in spec.actions for _ in range(a.repetitions)]
    edges = np.linspace(0, duration_s, len(sequence) + 1)
    return pd.DataFrame({
        "participant": participant, "task": task, "step": np.arange(len(sequence)),
        "action_id": sequence, "action": [spec.actions[a].name for a in sequence],
        "t_start": edges[:-1], "t_end": edges[1:] - 0.5, "confidence": 0.9,
        "flags": [[] for _ in sequence], "evidence_tags": [[1] for _ in sequence],
        "frame_start": (edges[:-1] * FPS).astype(int), "frame_end": (edges[1:] * FPS).astype(int),
        "corrected": False,
    })


def prepare(study: Study) -> dict[str, Path]:
    """Cached MCAPs of both recordings."""
    clip = textured_clip(CACHE / "clip_1080p30.mp4", CLIP_SECONDS, bit_rate=6_000_000, cell=8)
    mcaps = {}
    for role, minutes in MINUTES.items():
        task = getattr(study, f"{role}_task")
        mcap = CACHE / f"{role}.mcap"
        if not mcap.exists():
            source = loop_clip(clip, CACHE / f"{role}_{minutes}min.mp4", minutes)
            ingest_recording(source, mcap, participant="P99", task=task)
        mcaps[task] = mcap
    return mcaps


def read_messages_only(mcaps: dict[str, Path]) -> tuple[int, int, float]:
    """(messages, video bytes, seconds) to iterate every MCAP video message."""
    start = time.perf_counter()
    count = size = 0
    for mcap in mcaps.values():
        for _t, message in iter_video_messages(mcap):
            count += 1
            size += len(message.data)
    return count, size, time.perf_counter() - start


def run() -> list[dict]:
    """Measure and return benchmark rows (name, value, unit[, baseline, ratio, target])."""
    from pipeline.review import RecordingInputs, ReviewInputs, write_review

    study = load_study(ROOT / "sessions" / "study.toml")
    mcaps = prepare(study)
    recordings = {}
    for task, mcap in mcaps.items():
        detections = synthetic_detections(mcap, "P99", task)
        duration = (detections.t_ns.max() - detections.t_ns.min()) / 1e9
        recordings[task] = RecordingInputs(task, mcap, detections,
                                           synthetic_actions(study, task, "P99", duration))
    inputs = ReviewInputs(study=study, participant="P99", recordings=recordings, predictions=None,
                          weights=None, ratings=None, explanations=None, features=None)
    messages, video_bytes, read_s = read_messages_only(mcaps)
    with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
        start = time.perf_counter()
        result = write_review(inputs, Path(tmp) / "review.rrd")
        write_s = time.perf_counter() - start
    assert sum(result.video_samples.values()) == messages
    minutes = messages / FPS / 60
    return [
        {"name": "review.read_mcap_video_s", "value": read_s, "unit": "s"},
        {"name": "review.write_s", "value": write_s, "unit": "s", "baseline": "review.read_mcap_video_s",
         "ratio": write_s / read_s, "target": f"<= {TARGET_S:.0f} s"},
        {"name": "review.video_minutes", "value": minutes, "unit": "min"},
        {"name": "review.frames", "value": messages, "unit": "frames"},
        {"name": "review.detections", "value": messages * TAGS_PER_FRAME, "unit": "rows"},
        {"name": "review.video_mbit_s", "value": video_bytes * 8 / (messages / FPS) / 1e6, "unit": "Mbit/s"},
        {"name": "review.rrd_size_ratio", "value": result.bytes / (video_bytes + 1_000_000),
         "unit": "rrd/(video+1MB)", "target": "<= 1.2"},
    ]


if __name__ == "__main__":
    print_rows(run())
