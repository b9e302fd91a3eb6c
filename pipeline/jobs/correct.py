"""`pipeline correct`: one reviewer's change to a segmentation, written into the session's
corrections.toml (the one file besides the simulator's that the pipeline writes into a
session folder). The editing itself (numbering, validation, tomlkit) is the segment
stage's (`pipeline.segment.edit_corrections`); this module finds the files it needs.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import pyarrow as pa

from pipeline.io.atomic import refuse_special, write_text_atomic
from pipeline.io.tables import read_provenance
from pipeline.jobs import catalog
from pipeline.model.errors import InputError, OutputError
from pipeline.model.session import load_session
from pipeline.model.study import Study


def _parameters(output: Path) -> dict[str, Any]:
    """The parameters an output's provenance records ({} for an old or foreign file)."""
    try:
        return dict(read_provenance(output).get("parameters", {}))
    except (OSError, pa.ArrowException, KeyError, json.JSONDecodeError):
        return {}


def correct_session(study: Study, session_path: Path, out_dir: Path, change: Any, *,
                    segment_command: str) -> Any:
    """Write `change` (a `pipeline.segment.Change`) into the session's corrections.toml.

    Numbers steps as OUT/<P>/<task>.actions.parquet shows them and checks the change
    against the automatic segmentation of the same detections (re-derived here, without
    corrections). Writes only corrections.toml (atomically); returns the `Edited`.
    `segment_command` is what the refusal of a stale actions table tells to run."""
    from pipeline.segment import CORRECTIONS_FILE, edit_corrections, recording_timeline, segment_recording

    session = load_session(session_path, study, check_files=False)
    if change.task not in study.tasks:
        raise InputError(None, "--task", f"unknown task '{change.task}' (tasks: {', '.join(study.tasks)})")
    recording = session.recordings.get(change.task)
    if recording is None:
        raise InputError(session.manifest, "recordings", f"no '{change.task}' recording in this session")
    if recording.video is None:
        raise InputError(recording.demonstration, None, "a hand-annotated demonstration: correct it in "
                         "that file (corrections.toml fixes segmentations of video)")
    path = session.root / CORRECTIONS_FILE
    # Written only as a regular file of the session folder: a link's target or a pipe is not
    # the pipeline's to replace (and reading a FIFO would wait forever).
    refuse_special(path, hint=f"put the corrections in a regular file {path.name} of the session folder")
    catalog.require("detections", out_dir, session, change.task)
    actions_file = catalog.require("actions", out_dir, session, change.task)
    detections = catalog.read_table("detections", out_dir, session, change.task)
    detect_quality, t0 = catalog.segment_context(out_dir, session, change.task)
    auto = segment_recording(detections, study, task=change.task, participant=session.participant,
                             detect_quality=detect_quality, t0_ns=t0)
    try:
        data = path.read_bytes() if path.is_file() else None
        text = data.decode("utf-8") if data is not None else None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, None, f"cannot read corrections ({exc})") from None
    # The table shows the file as it is when it was segmented with these very bytes.
    made_with = _parameters(actions_file).get("corrections_sha256")
    current = made_with == (hashlib.sha256(data).hexdigest() if data is not None else None)
    edited = edit_corrections(text, path, study, change, auto.steps, recording_timeline(detections, t0),
                              catalog.read_table("actions", out_dir, session, change.task),
                              table_current=current,
                              actions_file=actions_file, segment_command=segment_command)
    try:
        write_text_atomic(path, edited.text)
    except OutputError as exc:  # the session folder, not --out: say so
        reason = exc.message.removeprefix("cannot write: ").split(" (check that --out")[0]
        raise OutputError(path, None, f"cannot write corrections: {reason} (the session folder must be "
                          f"writable; {path.name} is left as it was)") from None
    return edited



