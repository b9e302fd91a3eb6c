"""Benchmark a whole `pipeline run` of one 720p session whose videos have B-frames (issue 19).

The session is the simulator's (participant 7, 1280x720 at 30 fps, both tasks, questionnaire
included) with both videos re-encoded with 2 B-frames (x264 veryfast, CRF 23, 1 s GOP), as a
camera that records B-frames delivers them: ingest has to transcode both. The baseline,
measured in the same run: decoding both videos once with PyAV (threaded). The run is a fresh
`pipeline run` process on a fresh `--out` (best of BENCH_REPEAT, default 1, alternating with
the decode); then, for
where the time goes, the stages one command each on another fresh `--out` (`ingest`,
`detect`, `segment`, then `run`, which finds those up to date and does join, transfer and
review). Sessions are rendered once and cached under .bench/run/.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import av

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python bench/bench_run.py`
    sys.path.insert(0, str(ROOT))

from bench.common import print_rows, row  # noqa: E402

CACHE = ROOT / ".bench" / "run"
STUDY_TOML = ROOT / "sessions" / "study.toml"
USER = 7
TARGET = 5.0
PIPELINE = Path(sys.executable).parent / "pipeline"


def with_bframes(source: Path, out: Path) -> None:
    """`source` re-encoded with 2 B-frames (same frames, same timestamps)."""
    tmp = out.with_suffix(".tmp.mp4")
    with av.open(str(source)) as src, av.open(str(tmp), "w", format="mp4") as dst:
        stream = src.streams.video[0]
        stream.thread_type = "AUTO"
        rate = stream.average_rate or Fraction(30)
        enc = dst.add_stream("libx264", rate=rate)
        enc.width, enc.height, enc.pix_fmt = stream.width, stream.height, "yuv420p"
        enc.codec_context.time_base = stream.time_base
        enc.options = {"preset": "veryfast", "crf": "23", "bf": "2", "g": str(round(rate))}
        for frame in src.decode(stream):
            frame.pict_type = av.video.frame.PictureType.NONE
            dst.mux(enc.encode(frame))
        dst.mux(enc.encode(None))
    tmp.replace(out)


def session() -> Path:
    """The simulated 720p session with B-frame videos (rendered and re-encoded once)."""
    from pipeline.model.session import Simulated
    from pipeline.model.study import load_study
    from pipeline.simulate import simulate_session

    folder = CACHE / "session-720p-bframes"
    if (folder / "session.toml").is_file():
        return folder
    plain = CACHE / "session-720p"
    if not (plain / "session.toml").is_file():
        simulate_session(load_study(STUDY_TOML), plain, USER,
                         simulated=Simulated(seed=USER, user_id=USER, width=1280, height=720, fps=30.0))
    staging = CACHE / "session-720p-bframes.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(plain, staging, ignore=shutil.ignore_patterns("*.mp4", ".pipeline*"))
    for video in plain.glob("*.mp4"):
        with_bframes(video, staging / video.name)
    staging.rename(folder)
    return folder


def videos(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.mp4"))


def decode_once(paths: list[Path]) -> tuple[float, float]:
    """(wall seconds to decode every frame of `paths` with PyAV, threaded; seconds of video)."""
    start = time.perf_counter()
    seconds = 0.0
    for path in paths:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            frames = sum(1 for _ in container.decode(stream))
            seconds += frames / float(stream.average_rate)
    return time.perf_counter() - start, seconds


def pipeline(*words: str) -> float:
    """Wall seconds of one `pipeline` command in a fresh process (it must succeed)."""
    env = {**os.environ, "CI": "1"}
    start = time.perf_counter()
    done = subprocess.run([str(PIPELINE), *words, "--study", str(STUDY_TOML)], env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"pipeline {' '.join(words)} exited {done.returncode}: {done.stderr[-2000:]}")
    return wall


def fresh(name: str) -> Path:
    out = CACHE / name
    shutil.rmtree(out, ignore_errors=True)
    return out


def run() -> list[dict[str, Any]]:
    folder = session()
    decodes, runs = [], []
    for _ in range(int(os.environ.get("BENCH_REPEAT", "1"))):
        decodes.append(decode_once(videos(folder)))
        runs.append(pipeline("run", str(folder), "--out", str(fresh("out-run")), "--workers", "2"))
    decode_s, seconds = min(decodes)
    run_s = min(runs)
    out = fresh("out-stages")
    stages = {stage: pipeline(stage, str(folder), "--out", str(out), *extra)
              for stage, extra in (("ingest", ()), ("detect", ("--workers", "2")), ("segment", ()),
                                   ("run", ("--workers", "2")))}
    base = f"decode both videos once, PyAV threaded ({seconds:.1f} s of 1280x720 video, B-frames)"
    rows = [row(base, decode_s, "s", target=f"{seconds / decode_s:.1f}x real time"),
            row("pipeline run, fresh --out, 2 workers (ingest .. review, questionnaire included)", run_s,
                "s", base, run_s / decode_s, target=f"<= {TARGET:g}x decode")]
    names = {"ingest": "pipeline ingest (transcodes both: B-frames)", "detect": "pipeline detect --workers 2",
             "segment": "pipeline segment",
             "run": "then pipeline run (join, transfer, review; the rest up to date)"}
    for stage, wall in stages.items():
        rows.append(row(f"stage by stage: {names[stage]}", wall, "s", base, wall / decode_s))
    return rows


if __name__ == "__main__":
    print_rows(run())
