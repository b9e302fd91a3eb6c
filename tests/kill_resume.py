"""Kill and resume, the harness (tests/test_kill_resume.py runs a few points, `make faults` all):
run a command in its own process group with PIPELINE_KILL_AT set (pipeline/io/faults.py),
check it died of SIGKILL at that point, look for survivors, run the command again, compare
every output with a clean run's."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow.parquet as pq

from pipeline.io.layout import OUTPUT_MARKER
from pipeline.io.tables import PROVENANCE_KEY

ROOT = Path(__file__).resolve().parents[1]
EPOCH = "1700000000"
ROW_ID = "rerun.controls.RowId"  # SOURCE_DATE_EPOCH: provenance times equal across runs


@dataclass(frozen=True)
class Point:
    """Kill at the n-th `point` event of a process; n chosen from a clean run's census:
    `pick` a fraction of the busiest process's count, or "<label>#k": the k-th event with
    that label (commits: the k-th commit of that file)."""

    command: str  # "run" | "study"
    point: str
    pick: float | str

    @property
    def id(self) -> str:
        return f"{self.command}:{self.point}:{self.pick}"


def environment(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIPELINE_")}
    return {**env, "CI": "1", "SOURCE_DATE_EPOCH": EPOCH, "PYTHONPATH": str(ROOT), **extra}


def start(argv: list[str], log: Path, **extra: str) -> subprocess.Popen[bytes]:
    """`pipeline ARGV` as its own process group (so its survivors can be found), printing into
    `log`: a pipe would stay open as long as any survivor holds it."""
    with log.open("wb") as handle:
        return subprocess.Popen([sys.executable, "-m", "pipeline.cli", *argv], cwd=ROOT,
                                env=environment(**extra), stdout=handle, stderr=subprocess.STDOUT,
                                start_new_session=True)


def run(argv: list[str], log: Path, **extra: str) -> tuple[int, str]:
    process = start(argv, log, **extra)
    code = process.wait(timeout=900)
    survivors(process, wait_s=0)
    return code, log.read_text(errors="replace")


def census(trace: Path) -> list[tuple[int, str, str]]:
    """(pid, point, label) per checkpoint of a traced run, in order."""
    events = []
    for line in trace.read_text().splitlines():
        pid, point, *label = line.split(" ", 2)
        events.append((int(pid), point, label[0] if label else ""))
    return events


def kill_count(events: list[tuple[int, str, str]], point: Point) -> int:
    """The per-process event number to kill at (a fraction), or the run-wide number of the
    labelled event (a study run's tasks land on any of its worker processes)."""
    mine = [(pid, label) for pid, name, label in events if name == point.point]
    if isinstance(point.pick, float):
        busiest = max(Counter(pid for pid, _ in mine).values())
        return max(1, min(busiest, round(point.pick * busiest)))
    label, _, k = point.pick.partition("#")
    hits = [lab for _, lab in mine if lab == label]
    assert len(hits) >= int(k or 1), f"the clean run has {len(hits)} {point.point} events of {label}"
    return int(k or 1)


def kill_env(events: list[tuple[int, str, str]], point: Point, counter: Path) -> dict[str, str]:
    """The environment that kills the run at `point` (faults.py: PIPELINE_KILL_AT)."""
    n = kill_count(events, point)
    if isinstance(point.pick, float):
        return {"PIPELINE_KILL_AT": f"{point.point}={n}"}
    label = point.pick.partition("#")[0]
    return {"PIPELINE_KILL_AT": f"{point.point}@{label}={n}", "PIPELINE_KILL_COUNTER": str(counter)}


def session_processes(sid: int) -> list[int]:
    """Live processes of session `sid` (the killed command's process group and its children)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        state, session = fields[0], int(fields[3])
        if session == sid and state not in ("Z", "X"):
            found.append(int(entry.name))
    return found


def survivors(process: subprocess.Popen[bytes], wait_s: float = 10.0) -> list[int]:
    """Processes of the killed command still alive `wait_s` after it died; then ended (they are
    ours) so they cannot disturb the rerun."""
    deadline = time.monotonic() + wait_s
    alive = session_processes(process.pid)
    while alive and time.monotonic() < deadline:
        time.sleep(0.2)
        alive = session_processes(process.pid)
    for pid in alive:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    return alive


def leftovers(out: Path) -> list[str]:
    """Temporary files and folders: the pipeline's only hidden names besides its folder marker
    (`.<name>.tmp-*`, `.<name>.staging-*`, `.<name>.old-*`, see pipeline/io/atomic.py)."""
    return sorted(str(p.relative_to(out)) for p in out.rglob(".*") if p.name != OUTPUT_MARKER)


# --------------------------------------------------------------------------- outputs, compared


def _normal(value: Any, out: Path) -> Any:
    """Paths under the output folder written as <OUT>, so two output folders compare equal."""
    if isinstance(value, str):
        return value.replace(str(out), "<OUT>")
    if isinstance(value, dict):
        return {k: _normal(v, out) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_normal(v, out) for v in value]
    return value


def _mcap(path: Path, out: Path) -> dict[str, Any]:
    from mcap.reader import make_reader

    with path.open("rb") as handle:
        reader = make_reader(handle)
        messages = [(channel.topic, m.log_time, m.publish_time, m.data)
                    for _, channel, m in reader.iter_messages(log_time_order=True)]
        metadata = {m.name: {k: _normal(json.loads(v) if k == "json" else v, out)
                             for k, v in m.metadata.items()} for m in reader.iter_metadata()}
    return {"messages": messages, "metadata": metadata}


def _rrd(path: Path, out: Path) -> dict[str, list[Any]]:
    from rerun.chunk import RrdReader

    rows: dict[str, list[Any]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        keep = [name for name in batch.schema.names if name != ROW_ID]  # row ids are random
        rows.setdefault(chunk.entity_path, []).extend(_normal(batch.select(keep).to_pylist(), out))
    for entity in rows:  # chunks may be cut differently: compare rows in a stable order
        rows[entity].sort(key=repr)
    return rows


STATUS = Path("study", "status.parquet")


def _status(frame: pd.DataFrame) -> pd.DataFrame:
    """What a study run's status must keep across a resumption: the same tasks, each succeeded
    (done by this run or up to date from the killed one), failed or not run, with the same
    error. Times, durations and workers are the run's own."""
    kept = frame[["session", "participant", "recording", "stage", "error"]].copy()
    kept["state"] = frame.state.replace({"done": "succeeded", "up to date": "succeeded"})
    return kept


def snapshot(out: Path) -> dict[str, Any]:
    """Every output file's content (temporaries left out), comparable across output folders."""
    found: dict[str, Any] = {}
    for path in sorted(out.rglob("*")):
        relative = path.relative_to(out)
        if path.is_dir() or any(part.startswith(".") for part in relative.parts):
            continue
        if path.suffix == ".parquet":
            provenance = json.loads((pq.read_schema(path).metadata or {})[PROVENANCE_KEY])
            frame = pd.read_parquet(path)
            if relative == STATUS:
                frame = _status(frame)
            found[str(relative)] = (frame, _normal(provenance, out))
        elif path.suffix == ".mcap":
            found[str(relative)] = _mcap(path, out)
        elif path.suffix == ".json":
            found[str(relative)] = _normal(json.loads(path.read_text()), out)
        elif path.suffix == ".rrd":
            found[str(relative)] = _rrd(path, out)
        else:
            found[str(relative)] = path.read_bytes()
    return found


def assert_same_outputs(ours: dict[str, Any], clean: dict[str, Any]) -> None:
    assert sorted(ours) == sorted(clean)
    for name, value in clean.items():
        if name.endswith(".parquet"):
            pd.testing.assert_frame_equal(ours[name][0], value[0], obj=name)
            assert ours[name][1] == value[1], name
        else:
            assert ours[name] == value, name
