"""A simulated participant's session: overhead videos, truth, questionnaire, manifest.

The participant (ratings, weights, demonstrations: optimal ones, or noisy ones of the fitted
population with `[simulated] population = "published"`) comes from `simulate.study`; the
videos from `simulate.render`. Each part draws from its
own seeded stream, so re-rendering one recording reproduces it exactly.
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import tomli_w

from pipeline import __version__
from pipeline.io.atomic import atomic_path, staged_directory, write_text_atomic
from pipeline.io.layout import TRUTH_WEIGHTS_FILE
from pipeline.io.outputs import check_out_path, check_owner, survey, write_marker
from pipeline.io.provenance import sha256_file
from pipeline.model.errors import InputError
from pipeline.model.session import MANIFEST, RENDER_RECORD, Intrinsics, Session, Simulated, simulated_fields
from pipeline.model.study import Study
from pipeline.model.tasks import is_feasible
from pipeline.simulate.lens import draw_lens, lens_intrinsics
from pipeline.simulate.render import RenderSettings, effects_of, render_recording
from pipeline.simulate.study import (
    SyntheticParticipant,
    simulate_participant,
    synthetic_participant_rng,
    truth_table,
    write_qualtrics_export,
)

QUESTIONNAIRE = "questionnaire.csv"
TRUTH = "truth.csv"

ProgressFactory = Callable[[str], Callable[[int, int | None], None]]


# The simulated sessions take place on a weekday morning of the published study's season.
_FIRST_DAY = dt.datetime(2022, 2, 7, 9, 0, tzinfo=dt.UTC)


def seeded_start_times(seed: int, user_id: int, tasks: Sequence[str]) -> dict[str, dt.datetime]:
    """When each recording of a simulated session starts (the MCAP log times follow it): the
    same for the same seed and participant, the tasks 15 minutes apart."""
    rng = np.random.default_rng([seed, user_id, 0x5717])  # a stream of its own: renders unchanged
    start = _FIRST_DAY + dt.timedelta(weeks=int(rng.integers(0, 8)), days=int(rng.integers(0, 5)),
                                      minutes=int(rng.integers(0, 8 * 60)))
    return {task: start + dt.timedelta(minutes=15 * k) for k, task in enumerate(tasks)}


def manifest_document(participant: str, tasks: Sequence[str], *, questionnaire: str | None,
                      simulated: Simulated | None = None,
                      camera: Intrinsics | None = None) -> dict[str, Any]:
    """A session.toml as data: one video per task, named `<task>.mp4` beside the manifest; a
    simulated session's recordings get seeded start times."""
    document: dict[str, Any] = {"participant": participant}
    if questionnaire is not None:
        document["questionnaire"] = questionnaire
    document["recordings"] = {task: {"video": f"{task}.mp4"} for task in tasks}
    if camera is not None:
        document["camera"] = {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy,
                              "distortion": list(camera.distortion)}
    if simulated is not None:
        starts = seeded_start_times(simulated.seed, simulated.user_id, tasks)
        for task in tasks:
            document["recordings"][task]["start_time"] = starts[task]
    if simulated is not None:
        document["simulated"] = {"seed": simulated.seed, "user_id": simulated.user_id,
                                 "profile": simulated.profile, "width": simulated.width,
                                 "height": simulated.height, "fps": simulated.fps}
        if simulated.lens is not None:
            document["simulated"]["lens"] = simulated.lens
        if simulated.effects is not None:
            document["simulated"]["effects"] = list(simulated.effects)
        if simulated.population != "optimal":
            document["simulated"]["population"] = simulated.population
    return document


def manifest_text(participant: str, tasks: Sequence[str], simulated: Simulated,
                  camera: Intrinsics | None = None) -> str:
    return ("# A simulated session: the files it names are rendered on first use\n"
            "# (`pipeline run` renders them from [simulated] when they are missing).\n"
            + tomli_w.dumps(manifest_document(participant, tasks, questionnaire=QUESTIONNAIRE,
                                              simulated=simulated, camera=camera)))


def session_camera(study: Study, simulated: Simulated, number: int) -> Intrinsics | None:
    """The lens of a simulated session (one camera for all its recordings), or None: `lens`,
    else the wide lens when the session's effects have one (the `real` profile)."""
    effects = effects_of(RenderSettings(profile=simulated.profile, effects=simulated.effects))
    kind = simulated.lens or ("wide" if "lens" in effects else None)
    if kind is None:
        return None
    k1, k2 = draw_lens(np.random.default_rng([simulated.seed, number, 0]), kind)
    return lens_intrinsics(study.require_rig(), simulated.width, simulated.height, k1, k2)


COMMAND = "simulate session"
FORCE_HINT = "or --force to overwrite only the simulator's files in it"


def session_files(study: Study) -> list[str]:
    """The files a simulated session folder holds (what `--force` overwrites)."""
    return [*rendered_names((study.canonical_task, study.actual_task)), RENDER_RECORD, MANIFEST]


def rendered_names(tasks: Sequence[str]) -> list[str]:
    """The files a simulated session's render writes beside its manifest (and its record)."""
    return [f"{task}.mp4" for task in tasks] + [TRUTH, TRUTH_WEIGHTS_FILE, QUESTIONNAIRE]


def simulate_session(study: Study, out_dir: str | Path, user_id: int, *, simulated: Simulated,
                     sequences: Mapping[str, Sequence[int]] | None = None,
                     progress: ProgressFactory | None = None, force: bool = False) -> Path:
    """Render both recordings and write truth, questionnaire and manifest into `out_dir`.

    The participant is the one `simulate study --seed` makes with this User ID. `out_dir` is
    replaced whole when it is new, empty or made by the pipeline (pipeline/io/outputs.py);
    another folder is refused unless `force`, which overwrites the simulator's own files in
    it and leaves every other file where it is.
    """
    person = simulate_participant(study, user_id, synthetic_participant_rng(simulated.seed, user_id),
                                  population=simulated.population)
    out, inputs = Path(out_dir), [study.source]
    if force:
        real = check_out_path(out, inputs=inputs)
        check_owner(out, command=COMMAND)  # --force never writes into another command's folder
        if real.is_dir() and survey(real, command=COMMAND).foreign:
            render_session(study, out, person, simulated=simulated, sequences=sequences,
                           progress=progress)
            write_marker(out, command=COMMAND, files=session_files(study))
            return out / MANIFEST
    with staged_directory(out, command=COMMAND, inputs=inputs, hint=FORCE_HINT) as staging:
        render_session(study, staging, person, simulated=simulated, sequences=sequences,
                       progress=progress)
    return out / MANIFEST


def render_session(study: Study, out_dir: str | Path, person: SyntheticParticipant,
                   *, simulated: Simulated, sequences: Mapping[str, Sequence[int]] | None = None,
                   progress: ProgressFactory | None = None, write_manifest: bool = True) -> Path:
    """Render a synthetic participant's session into `out_dir`: a recording per task the
    participant has a sequence for (each the same video whichever others are rendered)."""
    out = Path(out_dir)
    simulated = Simulated(simulated.seed, person.number, simulated.profile, simulated.width,
                          simulated.height, simulated.fps, simulated.lens, simulated.effects,
                          simulated.population)
    chosen = dict(person.sequences)
    for task, sequence in (sequences or {}).items():
        result = is_feasible(study.tasks[task], list(sequence))
        if not result:
            raise InputError(None, f"--{task}", f"step {result.step}: {result.reason}")
        chosen[task] = tuple(sequence)
    person = type(person)(person.participant, person.number, person.weights, person.ratings, chosen)

    rig = study.require_rig()
    camera = session_camera(study, simulated, person.number)
    settings = RenderSettings(width=simulated.width, height=simulated.height, fps=simulated.fps,
                              profile=simulated.profile, camera=camera, effects=simulated.effects)
    out.mkdir(parents=True, exist_ok=True)
    truths, tasks = [], [t for t in (study.canonical_task, study.actual_task) if t in chosen]
    for k, task in enumerate((study.canonical_task, study.actual_task), start=1):
        if task not in chosen:
            continue
        truth = render_recording(rig, task, chosen[task], out_video=out / f"{task}.mp4",
                                 rng=np.random.default_rng([simulated.seed, person.number, k]),
                                 settings=settings,
                                 progress=progress(f"render {person.participant} {task}")
                                 if progress else None)
        truths.append(truth.assign(task=task))
    truth = pd.concat(truths, ignore_index=True)
    truth = truth[["task", *[c for c in truth.columns if c != "task"]]]
    with atomic_path(out / TRUTH) as tmp:
        truth.to_csv(tmp, index=False)
    with atomic_path(out / TRUTH_WEIGHTS_FILE) as tmp:
        truth_table([person]).to_csv(tmp, index=False)
    write_qualtrics_export(out / QUESTIONNAIRE, study, [person])
    write_text_atomic(out / RENDER_RECORD, json.dumps(
        {"simulated": simulated_fields(simulated), "pipeline": __version__,
         "files": {name: sha256_file(out / name) for name in rendered_names(tuple(tasks))}},
        indent=1) + "\n")
    manifest = out / MANIFEST
    if write_manifest:
        write_text_atomic(manifest, manifest_text(
            person.participant, tuple(tasks), simulated, camera))
    return manifest


def render_missing(study: Study, session: Session, progress: ProgressFactory | None = None) -> None:
    """First use of a simulated session, or its [simulated] changed since its files were
    rendered: render its files, keeping its manifest. A file the render record does not show
    as rendered (replaced since, or no record) is the user's, and is not overwritten."""
    assert session.simulated is not None
    record = session.render_record()
    ours = record["files"] if record is not None else {}
    for name in rendered_names((study.canonical_task, study.actual_task)):  # what the render writes
        path = session.root / name
        if path.exists() and ours.get(name) != sha256_file(path):
            changed = ("was replaced since it was rendered" if name in ours
                       else f"is not a file {RENDER_RECORD} shows as rendered")
            raise InputError(session.manifest, "simulated",
                             f"its files are to be rendered, but {path} {changed}: move it away "
                             f"(it is kept, not overwritten)")
    user_id = session.simulated.user_id
    person = simulate_participant(study, user_id, synthetic_participant_rng(session.simulated.seed, user_id),
                                  population=session.simulated.population)
    lens = session_camera(study, session.simulated, person.number)
    if lens != session.camera:  # detect would undistort with another lens than the one rendered
        wanted = ("no [camera]" if lens is None else
                  f"fx = {lens.fx}, fy = {lens.fy}, cx = {lens.cx}, cy = {lens.cy}, "
                  f"distortion = {list(lens.distortion)}")
        raise InputError(session.manifest, "camera",
                         f"[simulated] renders with {wanted}; the manifest's [camera] says otherwise")
    render_session(study, session.root, person, simulated=session.simulated, progress=progress,
                   write_manifest=False)
