"""Benchmark the detect stage on rendered 1080p30 video with 19 tags in view.

Rows: PyAV decode-only frames/s (the floor) and the straightforward loop (decode, grey
conversion, full-frame pupil-apriltags with defaults, one process) on the ~9 s clip;
the fast path (`detect_recording`) with 1 and 2 workers on the clip looped to 2
minutes (12 chunks of 10 s: a 9 s clip is one chunk, which one worker does alone);
the write (detections.parquet + MCAP channels); peak RSS of a whole `detect` (detect +
write, chunks spilled as `pipeline detect` does) in a fresh process for a 10-minute
recording and, with BENCH_DETECT_LONG=1, a 60-minute one; and issue 19's 4K rows: a 20.4 s
render at 3840x2160, 60 fps, detected with 2 workers (x real time, against decoding it alone
in the same run) and its peak RSS.

The machine is shared: 1 and 2 workers run alternately (best of 2 each), and besides the
wall-clock rates there is a figure other load does not distort: frames per CPU second of
the critical path (the main process's CPU time plus the busiest worker's), which is the
wall rate on idle cores as long as no worker sits idle (the "least busy worker" row: the
share of its life it was running or waiting for a CPU). Sources are rendered once and
cached under .bench/detect/.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python bench/bench_detect.py`
    sys.path.insert(0, str(ROOT))

from bench.common import print_rows, row  # noqa: E402
from pipeline.detect import detect_recording, write_detections  # noqa: E402
from pipeline.detect.video import decode_range  # noqa: E402
from pipeline.model.study import load_study  # noqa: E402

CACHE = ROOT / ".bench" / "detect"
WIDTH, HEIGHT, FPS = 1920, 1080, 30.0
TASK, SEQUENCE = "actual", [0]  # 4 corner + 15 object tags, ~9 s
STUDY = ROOT / "sessions" / "study.toml"
UHD_SEQUENCE, UHD_SEED = [0, 1, 2], 2  # 20.4 s of the actual task at 3840x2160, 60 fps
UHD_FPS = 60.0

_RSS_SCRIPT = """
import json, resource, sys
from pathlib import Path
from pipeline.detect import detect_recording, write_detections
from pipeline.model.study import load_study
if __name__ == "__main__":
    mcap, study = Path(sys.argv[1]), load_study(Path(sys.argv[2]))
    result = detect_recording(mcap, study, task=sys.argv[3], participant="P00", workers=2,
                              spill_dir=mcap.parent)  # as `pipeline detect` runs it
    write_detections(mcap, result, mcap.with_suffix(".detections.parquet"), provenance={})
    result.close()
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss over exec from the forking parent
    hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM"))
    print(json.dumps({"self": hwm, "frames": result.quality["frames"], "rows": result.quality["detections"],
                      "children": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))
"""


def clip(*, width: int = WIDTH, height: int = HEIGHT, fps: float = FPS, sequence: list[int] = SEQUENCE,
         seed: int = 3) -> Path:
    """The cached MCAP of `sequence` rendered by the simulator (1080p30 unless told), ingested."""
    from pipeline.ingest import ingest_recording
    from pipeline.simulate.render import RenderSettings, render_recording

    name = f"{TASK}_{height}p" if (width, height, fps, seed) == (WIDTH, HEIGHT, FPS, 3) \
        else f"{TASK}_{height}p{fps:g}_{'-'.join(map(str, sequence))}_seed{seed}"
    mcap = CACHE / f"{name}.mcap"
    if mcap.exists():
        return mcap
    CACHE.mkdir(parents=True, exist_ok=True)
    video = mcap.with_suffix(".mp4")
    rig = load_study(STUDY).require_rig()
    if not video.exists():  # the render is the expensive part: kept apart from the MCAP
        render_recording(rig, TASK, sequence, out_video=video, rng=np.random.default_rng(seed),
                         settings=RenderSettings(width, height, fps))
    ingest_recording(video, mcap, participant="P00", task=TASK)
    return mcap


def uhd_clip() -> Path:
    """The 4K60 render (UHD_SEQUENCE with seed UHD_SEED: 20.4 s), ingested."""
    return clip(width=3840, height=2160, fps=UHD_FPS, sequence=UHD_SEQUENCE, seed=UHD_SEED)


def looped(minutes: float) -> Path:
    """The clip repeated message by message (each repeat starts at its keyframe, so it
    decodes) to exactly `minutes` of video."""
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
    total = round(minutes * 60 * FPS)
    tmp = out.with_suffix(".tmp")
    with tmp.open("wb") as handle:
        writer = Writer(handle, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        writer.start()
        cid = writer.register_channel(channel.topic, channel.message_encoding,
                                      writer.register_schema(schema.name, schema.encoding, schema.data))
        for n in range(total):
            k, i = divmod(n, len(messages))
            m = messages[i][2]
            t = m.log_time + k * period
            writer.add_message(cid, t, m.data, t, n)
        writer.finish()
    tmp.replace(out)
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


class CpuWatch:
    """CPU seconds of this process and of each child process, sampled while a call runs
    (children are read every 50 ms until they exit: a worker's last 50 ms may be missed).

    Per worker also its main thread's time waiting for a CPU (runnable, not running: what
    other load costs) and its lifetime, from /proc/<pid>/schedstat: a worker that was
    running or runnable for all of its life never waited for work.
    """

    def __init__(self) -> None:
        self.children: dict[int, float] = {}
        self.queued: dict[int, float] = {}
        self.life: dict[int, tuple[float, float]] = {}
        self._stop = threading.Event()

    def _poll(self) -> None:
        me = psutil.Process()
        while not self._stop.is_set():
            now = time.time()
            for child in me.children(recursive=True):
                try:
                    times = child.cpu_times()
                    with open(f"/proc/{child.pid}/schedstat") as handle:
                        _run, wait, _n = (int(v) for v in handle.read().split())
                    born = child.create_time()
                except (psutil.Error, OSError, ValueError):
                    continue
                self.children[child.pid] = times.user + times.system
                self.queued[child.pid] = wait / 1e9
                self.life[child.pid] = (born, now)
            self._stop.wait(0.05)

    def __enter__(self) -> CpuWatch:
        self._main0 = time.process_time()
        self._wall0 = time.perf_counter()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self._wall0
        self._stop.set()
        self._thread.join()
        poller = sum(t.user_time + t.system_time for t in psutil.Process().threads()
                     if t.id == self._thread.native_id)  # still listed: joined, not reaped
        self.main = time.process_time() - self._main0 - poller

    @property
    def critical(self) -> float:
        """Main process CPU + the busiest worker's: the wall time on otherwise idle cores."""
        return self.main + max(self.children.values(), default=0.0)

    @property
    def total(self) -> float:
        return self.main + sum(self.children.values())

    @property
    def busy(self) -> float:
        """Least fraction of a worker's life spent running or waiting for a CPU (1.0: it never
        sat idle waiting for a chunk or on I/O)."""
        fractions = [(self.children[p] + self.queued[p]) / max(b - a, 1e-9)
                     for p, (a, b) in self.life.items()]
        return min(fractions, default=1.0)


def timed_detect(mcap: Path, study, workers: int) -> tuple[int, CpuWatch]:
    with CpuWatch() as watch:
        result = detect_recording(mcap, study, task=TASK, participant="P00", workers=workers)
    return result.quality["frames"], watch


def alternating(mcap: Path, study, repeat: int = 2) -> tuple[int, CpuWatch, CpuWatch]:
    """1 and 2 workers, alternately (load on a shared machine drifts): the best of each."""
    one = two = None
    frames = 0
    for _ in range(repeat):
        frames, a = timed_detect(mcap, study, 1)
        _frames, b = timed_detect(mcap, study, 2)
        one = a if one is None or a.wall < one.wall else one
        two = b if two is None or b.wall < two.wall else two
    assert one is not None and two is not None
    return frames, one, two


def timed_write(mcap: Path, study) -> tuple[int, float]:
    """CPU seconds of write_detections (Parquet + both MCAP channels) on a copy of `mcap`."""
    with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
        copy = Path(tmp) / mcap.name
        shutil.copy(mcap, copy)
        result = detect_recording(copy, study, task=TASK, participant="P00", workers=2)
        start = time.process_time()
        write_detections(copy, result, Path(tmp) / "d.parquet", provenance={})
        return result.quality["frames"], time.process_time() - start


def peak_rss_mb(mcap: Path) -> tuple[float, float, int]:
    """(main process, largest worker) peak RSS of a 2-worker `detect` in a fresh process, MB;
    and the detections it wrote. Runs on a copy (the MCAP gets the detection channels)."""
    with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
        copy = Path(tmp) / mcap.name
        shutil.copy(mcap, copy)
        out = subprocess.run([sys.executable, "-c", _RSS_SCRIPT, str(copy), str(STUDY), TASK],
                             check=True, capture_output=True, text=True, cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    usage = json.loads(out.stdout.strip().splitlines()[-1])
    return usage["self"] / 1024, usage["children"] / 1024, usage["rows"]


def uhd_rows(study) -> list[dict]:
    """Issue 19: detect at 4K60 (the 20.4 s render) with 2 workers, >= 2x real time, <= 500 MB."""
    mcap = uhd_clip()
    decode = _rate(decode_only, mcap)
    frames, two = timed_detect(mcap, study, 2)
    duration = frames / UHD_FPS
    main_mb, worker_mb, detections = peak_rss_mb(mcap)
    base = "detect 4K60: decode only (1 process)"
    return [
        row(base, decode, "frames/s", target=f"{decode / UHD_FPS:.2f}x real time"),
        row(f"detect 4K60 ({duration:.1f} s), 2 workers, wall: x real time", duration / two.wall, "x",
            base, frames / two.wall / decode, target=">= 2x real time"),
        row("detect 4K60, 2 workers, per CPU s of critical path: x real time", duration / two.critical, "x",
            target="the wall figure on idle cores"),
        row("load: 4K60 2-worker wall / its critical-path CPU time", two.wall / two.critical, "ratio",
            target="1 when idle"),
        row(f"detect 4K60 peak RSS ({detections} rows), main", main_mb, "MB", target="<= 500 MB"),
        row("detect 4K60 peak RSS, largest worker", worker_mb, "MB", target="<= 500 MB"),
    ]


def run() -> list[dict]:
    short = clip()
    two_min = looped(2.0)
    study = load_study(STUDY)

    decode = _rate(decode_only, short, repeat=2)
    loop = _rate(straightforward, short)
    frames, one, two = alternating(two_min, study)
    written, write_cpu = timed_write(two_min, study)
    base = "detect straightforward loop"
    rows = [
        row("detect decode only (1 process)", decode, "frames/s", base, decode / loop),
        row(base, loop, "frames/s", target="~20 frames/s"),
        row("detect 1 worker, wall", frames / one.wall, "frames/s", base, frames / one.wall / loop,
            target=">= 150 frames/s"),
        row("detect 2 workers, wall (shared machine: noisy)", frames / two.wall, "frames/s",
            "detect 1 worker, wall", one.wall / two.wall, target=">= 1.8x 1 worker"),
        row("detect 1 worker, per CPU s", frames / one.critical, "frames/s", base,
            frames / one.critical / loop),
        row("load: 1-worker wall / its CPU time", one.wall / one.critical, "ratio", target="1 when idle"),
        row("detect 2 workers, per CPU s of critical path", frames / two.critical, "frames/s",
            "detect 1 worker, per CPU s", one.critical / two.critical, target=">= 1.8x 1 worker"),
        row("detect 2 workers: main process CPU", 100 * two.main / two.total, "% of all CPU"),
        row("detect 2 workers: all CPU / 1 worker's", two.total / one.total, "ratio"),
        row("detect 2 workers: least busy worker", 100 * two.busy, "% of its life",
            target="~100 (never idle)"),
        row("detect write (Parquet + MCAP channels)", written / write_cpu, "frames/CPU s",
            "detect 1 worker, per CPU s", (written / write_cpu) / (frames / one.critical)),
    ]
    rows += uhd_rows(study)
    for minutes in (10, 60) if os.environ.get("BENCH_DETECT_LONG") else (10,):
        main_mb, worker_mb, detections = peak_rss_mb(looped(minutes))
        rows += [row(f"detect peak RSS {minutes} min ({detections} rows), main", main_mb, "MB",
                     target="<= 500 MB"),
                 row(f"detect peak RSS {minutes} min, largest worker", worker_mb, "MB", target="<= 500 MB")]
    return rows


if __name__ == "__main__":
    print_rows(run())
