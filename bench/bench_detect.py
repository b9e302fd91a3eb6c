"""Benchmark the detect stage on a ~10 s 1080p30 rendered clip with 19 tags in view.

Rows: PyAV decode-only frames/s (the floor), the straightforward loop (decode, grey
conversion, full-frame pupil-apriltags with defaults, one process), the fast path
(`detect_recording`, 1 and 2 workers), ratios to the straightforward loop, and the
peak RSS of a 2-worker detect run in a fresh process (with BENCH_DETECT_LONG=1 also on
the clip repeated to 10 minutes). The clip is rendered once and cached under .bench/detect/.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python bench/bench_detect.py`
    sys.path.insert(0, str(ROOT))

from bench.common import row  # noqa: E402
from pipeline.detect.stage import detect_recording  # noqa: E402
from pipeline.detect.video import decode_range  # noqa: E402
from pipeline.model.study import load_study  # noqa: E402

CACHE = ROOT / ".bench" / "detect"
WIDTH, HEIGHT, FPS = 1920, 1080, 30.0
TASK, SEQUENCE = "actual", [0]  # 4 corner + 15 object tags, ~9.6 s

_RSS_SCRIPT = """
import json, resource, sys
from pathlib import Path
from pipeline.model.rig import load_rig
from pipeline.model.study import load_study
from pipeline.detect.stage import detect_recording, load_detector_config
if __name__ == "__main__":
    study = load_study(Path(sys.argv[2]))
    result = detect_recording(Path(sys.argv[1]), study, study.require_rig(), sys.argv[3], "P00",
                              study.detector, workers=2)
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss over exec from the forking parent
    hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM"))
    print(json.dumps({"self": hwm, "frames": result.quality["frames"],
                      "children": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))
"""


def clip() -> Path:
    """The cached 1080p30 MCAP (rendered by the simulator, ingested)."""
    from pipeline.ingest.stage import ingest_recording
    from pipeline.simulate.render import RenderSettings, render_recording

    mcap = CACHE / f"{TASK}_{HEIGHT}p.mcap"
    if mcap.exists():
        return mcap
    CACHE.mkdir(parents=True, exist_ok=True)
    video = mcap.with_suffix(".mp4")
    rig = load_study(ROOT / "sessions" / "study.toml").require_rig()
    render_recording(rig, TASK, SEQUENCE, out_video=video, rng=np.random.default_rng(3),
                     settings=RenderSettings(WIDTH, HEIGHT, FPS))
    ingest_recording(video, mcap, participant="P00", task=TASK)
    return mcap


def long_clip(minutes: float = 10.0) -> Path:
    """The clip repeated to `minutes` (keyframe-aligned, so it decodes): for the memory bound."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    source = clip()
    out = CACHE / f"{TASK}_{HEIGHT}p_{minutes:g}min.mcap"
    if out.exists():
        return out
    with source.open("rb") as handle:
        messages = [(s, c, m) for s, c, m in make_reader(handle).iter_messages()]
    schema, channel = messages[0][0], messages[0][1]
    period = messages[-1][2].log_time - messages[0][2].log_time + round(1e9 / FPS)
    repeats = int(np.ceil(minutes * 60 * 1e9 / period))
    with out.open("wb") as handle:
        writer = Writer(handle, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        writer.start()
        cid = writer.register_channel(channel.topic, channel.message_encoding,
                                      writer.register_schema(schema.name, schema.encoding, schema.data))
        n = 0
        for k in range(repeats):
            for _s, _c, m in messages:
                t = m.log_time + k * period
                writer.add_message(cid, t, m.data, t, n)
                n += 1
        writer.finish()
    return out


def decode_only(mcap: Path) -> int:
    return sum(1 for _ in decode_range(mcap))


def straightforward(mcap: Path) -> int:
    """What one would write first: decode, convert to grey, detect on the full frame."""
    import av

    from pipeline.detect.search import SafeDetector
    from pipeline.io.mcap_video import iter_video_messages

    detector = SafeDetector("tag36h11")  # pupil-apriltags' defaults (with a fixed destructor)
    decoder = av.CodecContext.create("h264", "r")
    frames = 0
    for _t, message in iter_video_messages(mcap):
        for frame in decoder.decode(av.Packet(message.data)):
            detector.detect(frame.to_ndarray(format="gray"))
            frames += 1
    for frame in decoder.decode(None):
        detector.detect(frame.to_ndarray(format="gray"))
        frames += 1
    return frames


def _rate(fn, mcap: Path, repeat: int = 1) -> float:
    best = float("inf")
    frames = 0
    for _ in range(repeat):
        start = time.perf_counter()
        frames = fn(mcap)
        best = min(best, time.perf_counter() - start)
    return frames / best


def peak_rss_mb(mcap: Path) -> tuple[float, float]:
    """(main process, largest worker) peak RSS of a 2-worker detect run, MB."""
    out = subprocess.run([sys.executable, "-c", _RSS_SCRIPT, str(mcap),
                          str(ROOT / "sessions" / "study.toml"), TASK],
                         check=True, capture_output=True, text=True, cwd=ROOT)
    usage = json.loads(out.stdout.strip().splitlines()[-1])
    return usage["self"] / 1024, usage["children"] / 1024


def run() -> list[dict]:
    mcap = clip()
    study = load_study(ROOT / "sessions" / "study.toml")
    config = study.detector

    def fast(workers: int):
        return lambda path: detect_recording(path, study, task=TASK, participant="P00", config=config,
                                             workers=workers).quality["frames"]

    decode = _rate(decode_only, mcap, repeat=2)
    loop = _rate(straightforward, mcap)
    fast1 = _rate(fast(1), mcap, repeat=2)
    fast2 = _rate(fast(2), mcap, repeat=2)
    main_mb, worker_mb = peak_rss_mb(mcap)
    base = "detect straightforward loop"
    long_rows = []
    if os.environ.get("BENCH_DETECT_LONG"):  # ~1 min more: a 10-minute recording's peak RSS
        long_main, long_worker = peak_rss_mb(long_clip())
        long_rows = [row("detect peak RSS 10 min, main process", long_main, "MB", target="<= 1024 MB"),
                     row("detect peak RSS 10 min, largest worker", long_worker, "MB",
                         target="<= 1024 MB")]
    return [
        row("detect decode only (1 process)", decode, "frames/s", base, decode / loop),
        row(base, loop, "frames/s", target="~20 frames/s"),
        row("detect fast path, 1 worker", fast1, "frames/s", base, fast1 / loop),
        row("detect fast path, 2 workers", fast2, "frames/s", base, fast2 / loop,
            target=">= 150 frames/s"),
        row("detect peak RSS, main process", main_mb, "MB", target="<= 1024 MB"),
        row("detect peak RSS, largest worker", worker_mb, "MB", target="<= 1024 MB"),
        *long_rows,
    ]


if __name__ == "__main__":
    for r in run():
        ratio = f"  {r['ratio']:.1f}x {r['baseline']}" if r.get("ratio") is not None else ""
        print(f"{r['name']:<36} {r['value']:>9.1f} {r['unit']:<9} {r.get('target', ''):<16}{ratio}")
