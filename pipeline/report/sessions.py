"""Per-recording summaries over an output folder, for the segmentation-quality notebook.

Everything is read from what the stages wrote into the participant folders
(`<task>.actions.parquet`, `<task>.quality.json`); the simulator's truth of a
simulated session is found through the provenance of the participant's transfer
tables, which name the session manifest (`truth.csv` lies beside it).
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from pipeline.io.tables import PROVENANCE_ERRORS, read_provenance
from pipeline.model.errors import InputError
from pipeline.report.query import catalog

TRUTH_FILE = "truth.csv"
QUALITY_SUFFIX = ".quality.json"


def resolve_output_folder(value: str | Path, *, made_by: str) -> Path:
    """The notebook's OUT parameter as a folder: absolute as given; relative to the current
    folder, else to the project folder above it (Jupyter starts notebooks in notebooks/)."""
    path = Path(value).expanduser()
    candidates = [path] if path.is_absolute() else [
        Path.cwd() / path, *(p / path for p in Path.cwd().parents if (p / "pyproject.toml").is_file())]
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise InputError(path, None, f"output folder not found: run `{made_by}` first, or set OUT")


def _participant_folders(out: Path) -> tuple[Path, ...]:
    try:
        return catalog(out).participant_dirs
    except InputError:
        return ()


def quality_reports(out: str | Path) -> pd.DataFrame:
    """One row per segmented recording: frames, events kept and dropped, steps flagged,
    rejected detections, homography error and bumps (from `<task>.quality.json`)."""
    rows = []
    for folder in _participant_folders(Path(out)):
        for path in sorted(folder.glob(f"*{QUALITY_SUFFIX}")):
            q = json.loads(path.read_text())
            rows.append({
                "participant": q["participant"], "task": q["task"], "frames": q["frames"],
                "duration_s": q["duration_s"], "events": q["events"],
                "dropped_events": len(q["dropped_events"]), "flagged_steps": len(q["flagged_steps"]),
                "raw_sequence_feasible": q["raw_feasible"],
                "rejected_detections": sum(q["rejected_detections"].values()),
                "homography_error_px": q["homography"].get("reprojection_error_px"),
                "camera_bumps": q["homography"].get("bumps"),
                "corrections_applied": q["corrections_applied"]})
    return pd.DataFrame(rows, columns=[
        "participant", "task", "frames", "duration_s", "events", "dropped_events", "flagged_steps",
        "raw_sequence_feasible", "rejected_detections", "homography_error_px", "camera_bumps",
        "corrections_applied"])


def tag_visibility(out: str | Path) -> pd.DataFrame:
    """One row per (recording, tag): the fraction of frames the tag was seen in."""
    rows = []
    for folder in _participant_folders(Path(out)):
        for path in sorted(folder.glob(f"*{QUALITY_SUFFIX}")):
            q = json.loads(path.read_text())
            for tag, seen in q["tag_visibility"].items():
                rows.append({"participant": q["participant"], "task": q["task"], "tag_id": int(tag),
                             "object": seen["name"], "frames_seen": seen["frames_seen"],
                             "visible_fraction": seen["visible_fraction"]})
    return pd.DataFrame(rows, columns=["participant", "task", "tag_id", "object", "frames_seen",
                                       "visible_fraction"])


def simulator_truth(folder: Path) -> Path | None:
    """`truth.csv` of the simulated session a participant folder was made from, if any.

    Provenance records paths as the run was given them: a relative one is relative to the
    folder the pipeline ran in, which is unknown here, so it is tried from the current folder
    and from each folder above the participant folder (`make run` runs in the project folder,
    the parent of `out/`).
    """
    for table in ("weights", "predictions"):
        path = folder / f"{table}.parquet"
        if not path.is_file():
            continue
        try:
            manifest = read_provenance(path).get("inputs", {}).get("session", {}).get("path")
        except PROVENANCE_ERRORS:  # no provenance: nothing to follow
            manifest = None
        if not manifest:
            continue
        relative = Path(manifest)
        bases = [Path()] if relative.is_absolute() else [Path.cwd(), *folder.resolve().parents]
        for base in bases:
            truth = base / relative.parent / TRUTH_FILE
            if truth.is_file():
                return truth
    return None


def truth_errors(out: str | Path) -> pd.DataFrame:
    """Segmented against simulated truth, per recording: the edit distance of the action
    sequence, the wrong steps (and which of them carry no flag), the largest t_end error
    over steps whose action is right (`pipeline.simulate.scoring.score_recording`)."""
    from pipeline.simulate import score_recording

    rows = []
    for folder in _participant_folders(Path(out)):
        truth_file = simulator_truth(folder)
        if truth_file is None:
            continue
        truth = pd.read_csv(truth_file)
        for path in sorted(folder.glob("*.actions.parquet")):
            task = path.name.removesuffix(".actions.parquet")
            if not (truth.task == task).any():
                continue
            score = score_recording(pd.read_parquet(path), truth[truth.task == task], folder.name,
                                    task=task, profile="")
            rows.append({"participant": folder.name, "task": task, "truth": str(truth_file),
                         "steps": score.steps, "exact": score.exact,
                         "edit_distance": score.edit_distance,
                         "wrong_steps": list(score.wrong_steps),
                         "wrong_and_unflagged": list(score.unflagged_wrong),
                         "max_t_end_error_s": score.max_t_end_error_s})
    return pd.DataFrame(rows, columns=["participant", "task", "truth", "steps", "exact",
                                       "edit_distance", "wrong_steps", "wrong_and_unflagged",
                                       "max_t_end_error_s"])
