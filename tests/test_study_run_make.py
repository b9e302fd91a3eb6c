"""Every task of `study run` is one `make` of a declared stage (pipeline/jobs/tasks.py,
study_stages.py): the render of a simulated session and the study tables too, the study's key
holding the sessions whose transfer succeeded (`outcome.blocker`'s rule)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pandas as pd
import pytest

from pipeline.jobs.make import STAGES, Context, Key, stage_of
from pipeline.jobs.outcome import DONE, FAILED, NOT_RUN, Options, Outcome
from pipeline.jobs.plan import SessionPlan, plan_tasks
from pipeline.jobs.tasks import run_task
from pipeline.model.errors import InputError
from pipeline.model.session import load_session

SIMULATED = ('participant = "P07"\nquestionnaire = "questionnaire.csv"\n'
             '[recordings.canonical]\nvideo = "canonical.mp4"\n[recordings.actual]\nvideo = "actual.mp4"\n'
             '[simulated]\nseed = 8\nuser_id = 7\n')
ANNOTATED = ('participant = "P02"\nquestionnaire = "questionnaire.csv"\n'
             '[recordings.canonical]\ndemonstration = "canonical.csv"\n'
             '[recordings.actual]\ndemonstration = "actual.csv"\n')


@pytest.fixture()
def plans(study, tmp_path) -> list[SessionPlan]:
    """A simulated session whose files are not rendered yet, and an annotated one."""
    found = []
    for folder, manifest in (("a-sim", SIMULATED), ("b-annotated", ANNOTATED)):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "session.toml").write_text(manifest)
        found.append(SessionPlan(folder, tmp_path / folder,
                                 load_session(tmp_path / folder, study, check_files=False)))
    return found


def test_every_task_of_a_study_run_is_a_declared_stage(plans):
    specs, _ = plan_tasks(plans)
    planned = {spec.stage for spec in specs}
    assert planned == {"render", "ingest", "detect", "segment", "transfer", "review", "study"}
    for name in planned:
        assert stage_of(name).name == name
    assert set(planned) <= set(STAGES)


def test_each_task_runs_its_stage_through_make(study, plans, tmp_path, monkeypatch):
    """Every declared stage's function replaced by one that records its key and the provenance
    `make` made: a task that bypassed `make` would leave no call; the study's key joins only
    the sessions whose transfer succeeded, and its record is `study run`'s."""
    calls: dict[str, list[tuple[Key, dict[str, Any]]]] = {}
    failing = {"transfer/a-sim"}

    def recording(name: str):
        def run(context: Context, key: Key, record: dict[str, Any]) -> Outcome:
            calls.setdefault(name, []).append((key, record))
            if f"{name}/{key.folder}" in failing:  # a session stage's bad input is raised
                raise InputError(tmp_path / str(key.folder), None, "bad")
            # what the transfer task reads back for its status line
            tables = SimpleNamespace(predictions=pd.DataFrame({"method": ["m"], "accuracy": [0.5]}))
            return Outcome(key.folder, key.participant, key.recording, name, DONE, tables=tables)
        return run

    stage_of("study")  # the declarations are loaded before they are replaced
    for name, stage in list(STAGES.items()):
        # nothing to check or skip: no files behind these sessions
        monkeypatch.setitem(STAGES, name, replace(
            stage, run=recording(name), current=lambda c, k, r: None, sources=lambda c, k: {},
            parameters=lambda c, k: {}, inputs=(), prepare=None, skip=None, refuse_outputs=False))
    specs, _ = plan_tasks(plans)
    done: dict[str, Outcome] = {}
    for spec in specs:  # in plan order: every task's upstream is done before it
        done[spec.key] = run_task(spec, study, Options(out=tmp_path / "out"), *(done[k] for k in spec.needs))
    assert {spec.stage for spec in specs} == set(calls)
    assert [key.recording for key, _ in calls["ingest"]] == ["canonical", "actual"]
    assert [(key.folder, key.recording) for key, _ in calls["render"]] == [("a-sim", None)]
    assert [key.folder for key, _ in calls["review"]] == ["b-annotated"]
    assert done["transfer/a-sim"].state == FAILED
    assert done["review/a-sim"].state == NOT_RUN  # after a failed transfer: the upstream rule
    (key, record), = calls["study"]
    assert key.session is None and key.joined == (("b-annotated", "P02"),)
    assert [folder for folder, _ in key.manifests] == ["a-sim", "b-annotated"]
    assert record["stage"] == "study run" and calls["render"][0][1]["stage"] == "render"
    assert done["study"].state == DONE


def test_the_study_with_no_transfer_that_succeeded_is_not_run(study, tmp_path):
    """The study stage itself (not replaced): no session to join, an empty study folder."""
    manifest = tmp_path / "s" / "session.toml"
    failed = Outcome("s", "P01", None, "transfer", FAILED, "error: bad")
    spec = next(s for s in plan_tasks([])[0] if s.stage == "study")
    outcome = run_task(replace(spec, manifests=(("s", manifest),)), study, Options(out=tmp_path / "out"),
                       failed)
    assert (outcome.stage, outcome.state) == ("study", NOT_RUN)
    assert outcome.error == "no session's transfer succeeded"
    assert sorted(p.name for p in (tmp_path / "out" / "study").iterdir() if not p.name.startswith(".")) == []
    assert Path(tmp_path / "out" / "study").is_dir()
