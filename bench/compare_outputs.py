"""Do two revisions of the pipeline write the same outputs and print the same things?

    .venv/bin/python bench/compare_outputs.py main HEAD [--work DIR] [--quick]

Each revision is exported (`git archive`) and run from the same folder, with the same absolute
output paths and SOURCE_DATE_EPOCH set, so provenance (paths, times) is the same too:

- `pipeline run` on the bundled example (rendered once, shared), twice (written, then up to date);
  `pipeline segment` into an empty --out (exit 2: the detections are missing);
- `study run` over annotated sessions like the suite's (three simulated participants, CSV
  demonstrations), one with an unknown task (its load fails: exit 1), and the example session;
- `study reproduce` on the published study (../shared/study-2022) and on the simulated one.

Compared: exit codes, stdout and stderr (progress bars are off in a pipe; a local cluster's port
aside), and every file written: Parquet by content (schema, metadata and rows), JSON parsed,
PNG by pixels and text, MCAP record by record, anything else byte for byte; `status.parquet` by
its rows without times, worker and CPU, an output folder's record by the names of the files it
lists, and Rerun recordings (`.rrd`, which carry a random recording id) only by name. `--quick` leaves out
the example session (its rendering and detection take minutes). Prints one line per difference;
exit 1 if there is any.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parent.parent
EPOCH = "1700000000"


def export(rev: str, target: Path) -> None:
    target.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "pipeline", "sessions", "schemas"],
                             check=True, capture_output=True).stdout
    with tempfile.TemporaryFile() as handle:
        handle.write(archive)
        handle.seek(0)
        with tarfile.open(fileobj=handle) as tar:
            tar.extractall(target, filter="data")


def commands(work: Path, *, quick: bool) -> list[tuple[str, list[str]]]:
    out = work / "out"
    runs = []
    if not quick:
        runs += [("run-example", ["run", str(work / "example" / "sessions" / "example"), "--out",
                                  str(out / "run")]),
                 ("run-example-again", ["run", str(work / "example" / "sessions" / "example"), "--out",
                                        str(out / "run")]),
                 ("segment-missing", ["segment", str(work / "example" / "sessions" / "example"), "--out",
                                      str(out / "empty")])]
    runs += [("study-run", ["study", "run", str(work / "annotated" / "sessions"), "--out", str(out / "study"),
                            "--trials", "10", "--workers", "2"]),
             ("study-run-again", ["study", "run", str(work / "annotated" / "sessions"), "--out",
                                  str(out / "study"), "--trials", "10", "--workers", "2"]),
             ("reproduce-published", ["study", "reproduce", "--data",
                                      str(ROOT.parent / "shared" / "study-2022"),
                                      "--out", str(out / "published"), "--trials", "10"]),
             ("reproduce-simulated", ["study", "reproduce", "--data", str(work / "annotated" / "data"),
                                      "--out", str(out / "simulated"), "--trials", "10"])]
    return runs


def prepare(work: Path, source: Path, *, quick: bool) -> None:
    """The sessions both revisions run on, made once (with the first revision's code)."""
    env = {**os.environ, "PYTHONPATH": str(source), "CI": "1", "SOURCE_DATE_EPOCH": EPOCH}
    script = f"""
from pathlib import Path
from pipeline.model.study import load_study
from pipeline.simulate.study import simulate_study
work = Path({str(work)!r})
study = load_study(None)
root = work / "annotated"
people = simulate_study(study, root / "data", 3, seed=2)
for person in people:
    folder = root / "sessions" / person.participant
    folder.mkdir(parents=True)
    for task in ("canonical", "actual"):
        rows = "".join(f"{{k + 1}},{{study.tasks[task].actions[a].name}}\\n"
                       for k, a in enumerate(person.sequences[task]))
        (folder / f"{{task}}.csv").write_text("step,action\\n" + rows)
    (folder / "session.toml").write_text(
        f'participant = "{{person.participant}}"\\nquestionnaire = "../../data/survey_data.csv"\\n'
        '[recordings.canonical]\\ndemonstration = "canonical.csv"\\n'
        '[recordings.actual]\\ndemonstration = "actual.csv"\\n')
bad = root / "sessions" / "P99"
bad.mkdir()
(bad / "session.toml").write_text('participant = "P99"\\n[recordings.assembly]\\ndemonstration = "a.csv"\\n')
"""
    subprocess.run([sys.executable, "-c", script], env=env, check=True, cwd=work)
    if quick:
        return
    example = work / "example" / "sessions"
    example.mkdir(parents=True)
    shutil.copytree(source / "sessions" / "example", example / "example")
    shutil.copy(source / "sessions" / "study.toml", example / "study.toml")
    render = ("from pathlib import Path; from pipeline.model.study import find_study, load_study; "
              "from pipeline.jobs import prepare_session; "
              f"p = Path({str(example / 'example')!r}); prepare_session(p, load_study(find_study(p).path))")
    subprocess.run([sys.executable, "-c", render], env=env, check=True, cwd=work)
    # the study run's sessions: the annotated ones and the (rendered) example
    shutil.copytree(example / "example", work / "annotated" / "sessions" / "example")


def run_revision(rev: str, work: Path, results: Path, *, quick: bool) -> None:
    source = work / "src"  # the same path for both: provenance names the packaged study.toml
    shutil.rmtree(source, ignore_errors=True)
    export(rev, source)
    if not (work / "annotated").exists():
        prepare(work, source, quick=quick)
    env = {**os.environ, "PYTHONPATH": str(source), "CI": "1", "SOURCE_DATE_EPOCH": EPOCH, "COLUMNS": "200"}
    shutil.rmtree(work / "out", ignore_errors=True)
    (work / "out").mkdir()
    printed = {}
    for name, argv in commands(work, quick=quick):
        done = subprocess.run([sys.executable, "-m", "pipeline", *argv], env=env, cwd=work,
                              capture_output=True, text=True)
        printed[name] = {"exit": done.returncode, "stdout": done.stdout, "stderr": done.stderr}
        print(f"{rev}: {name}: exit {done.returncode}", flush=True)
    (work / "out" / "printed.json").write_text(json.dumps(printed, indent=1))
    shutil.rmtree(results, ignore_errors=True)
    shutil.move(work / "out", results)


STATUS_VARIABLE = ("start", "end", "duration_s", "duration", "cpu_s", "worker")


# Where an earlier version of this script exported each revision (src-<rev>); now both use src/.
SOURCE = re.compile(rb"/src-[^/]+/")


def normalised(data: bytes) -> bytes:
    return SOURCE.sub(b"/src/", data)


def same_parquet(a: Path, b: Path) -> str | None:
    ta, tb = pq.read_table(a), pq.read_table(b)
    ta, tb = (t.replace_schema_metadata({k: normalised(v) for k, v in (t.schema.metadata or {}).items()})
              for t in (ta, tb))
    if a.name == "status.parquet":
        ta, tb = (t.drop_columns(list(STATUS_VARIABLE)).replace_schema_metadata(None) for t in (ta, tb))
        # a bug's traceback names the source folder of its revision
        keep = [c for c in ta.column_names if c != "detail"]
        ta, tb = ta.select(keep), tb.select(keep)
    if ta.schema != tb.schema or ta.schema.metadata != tb.schema.metadata:
        return "schema or metadata differ"
    return None if ta.equals(tb) else "rows differ"


def json_content(path: Path) -> object:
    """Parsed; an output folder's record (.assembly-pipeline.json) by the names of the files it
    lists: their digests follow their bytes (a status table's times, a recording's random id),
    which are compared file by file."""
    data = json.loads(normalised(path.read_bytes()))
    if path.name == ".assembly-pipeline.json" and isinstance(data.get("files"), dict):
        data["files"] = sorted(data["files"])
    return data


def png_content(path: Path) -> tuple:
    """Pixels and text chunks (the provenance record), the source folder's name aside."""
    from PIL import Image

    with Image.open(path) as image:
        text = {k: normalised(str(v).encode()) for k, v in getattr(image, "text", {}).items()}
        return image.size, image.mode, image.tobytes(), sorted(text.items())


def mcap_records(path: Path) -> list[tuple]:
    from mcap.reader import make_reader

    with path.open("rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        channels = (sorted((c.topic, c.message_encoding, dict(c.metadata)) for c in summary.channels.values())
                    if summary else [])
        messages = [(channel.topic, message.log_time, message.publish_time, message.data)
                    for _, channel, message in reader.iter_messages(log_time_order=False)]
        metadata = sorted((m.name, sorted(m.metadata.items())) for m in reader.iter_metadata())
    return [tuple(map(str, channels)), tuple(metadata), tuple(messages)]


def printed_form(text: object) -> object:
    """What a command printed, the local cluster's port (a free one, chosen by the OS) aside."""
    return re.sub(r"tcp://127\.0\.0\.1:\d+", "tcp://127.0.0.1:PORT", text) if isinstance(text, str) else text


def compare(a: Path, b: Path) -> list[str]:
    found = []
    files_a = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    files_b = {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    for only, where in ((files_a - files_b, "only in the first"), (files_b - files_a, "only in the second")):
        found += [f"{p}: {where}" for p in sorted(only)]
    for rel in sorted(files_a & files_b):
        pa_, pb = a / rel, b / rel
        if rel.name == "printed.json":
            pa_printed, pb_printed = json.loads(pa_.read_text()), json.loads(pb.read_text())
            for name in pa_printed:
                for what in ("exit", "stdout", "stderr"):
                    theirs = pb_printed.get(name, {}).get(what)
                    if printed_form(pa_printed[name][what]) != printed_form(theirs):
                        found.append(f"{name}: {what} differs:\n--- first\n{pa_printed[name][what]}\n"
                                     f"--- second\n{pb_printed.get(name, {}).get(what)}")
            continue
        if rel.suffix == ".rrd":
            continue
        if rel.suffix == ".parquet":
            why = same_parquet(pa_, pb)
        elif rel.suffix == ".json":
            same = json_content(pa_) == json_content(pb)
            why = None if same else "content differs"
        elif rel.suffix == ".png":
            why = None if png_content(pa_) == png_content(pb) else "pixels or text differ"
        elif rel.suffix == ".mcap":
            why = None if mcap_records(pa_) == mcap_records(pb) else "records differ"
        else:
            why = None if normalised(pa_.read_bytes()) == normalised(pb.read_bytes()) else "bytes differ"
        if why:
            found.append(f"{rel}: {why}")
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("first")
    parser.add_argument("second")
    parser.add_argument("--work", type=Path, default=None, help="a new folder (default: a temporary one)")
    parser.add_argument("--quick", action="store_true", help="without the example session")
    parser.add_argument("--keep-first", action="store_true",
                        help="reuse the first revision's results already in --work")
    parser.add_argument("--compare-only", action="store_true",
                        help="compare the results already in --work, run nothing")
    parser.add_argument("--first-only", action="store_true",
                        help="run the first revision only (for --keep-first)")
    args = parser.parse_args()
    work = (args.work or Path(tempfile.mkdtemp(prefix="compare-outputs-"))).resolve()
    work.mkdir(parents=True, exist_ok=True)
    for rev, name in ((args.first, "first"), (args.second, "second")):
        if args.compare_only or name == "first" and args.keep_first and (work / name).is_dir():
            continue  # made by an earlier call with the same --work
        run_revision(rev, work, work / name, quick=args.quick)
        if args.first_only:
            return 0
    found = compare(work / "first", work / "second")
    for line in found:
        print(line)
    files = sum(1 for p in (work / "first").rglob("*") if p.is_file())
    count = len(commands(work, quick=args.quick))
    print(f"{args.first} vs {args.second}: {files} files and {count} commands "
          f"compared, {len(found)} difference(s) (in {work})")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
