"""The study declaration: loading, validation with key paths, new tasks by TOML alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.model.errors import InputError
from pipeline.model.study import load_study
from pipeline.model.tasks import build_task_graph, is_feasible
from tests.helpers import ROOT

THIRD_TASK = """
[tasks.shelf]
title = "A small shelf: two boards, a dowel each, one screw"

[[tasks.shelf.actions]]
id = 0
name = "place board"
part = "board"
repetitions = 2
ratings = { physical = "S1_1", mental = "S2_1" }

[[tasks.shelf.actions]]
id = 1
name = "insert dowel"
part = "board"
repetitions = 2
requires = [{ action = "place board", count = "per_repetition" }]
ratings = { physical = "S1_2", mental = "S2_2" }

[[tasks.shelf.actions]]
id = 2
name = "screw bracket"
part = "bracket"
tool = "screwdriver"
requires = [{ action = "insert dowel" }]
ratings = { physical = "S1_3", mental = "S2_3" }
"""


def write_study(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(text)
    return path


def test_published_tasks_are_declared(study):
    assert study.canonical.n_actions == 6 and study.canonical.n_steps == 6
    assert study.actual.n_actions == 8 and study.actual.n_steps == 17
    screw = study.actual.actions[4]
    assert screw.tool == "screwdriver" and screw.repetitions == 4
    assert screw.requires[0].action == 2 and screw.requires[0].per_repetition
    assert study.actual.actions[7].requires[0].action == 6
    assert not study.actual.actions[7].requires[0].per_repetition
    assert study.canonical.actions[0].ratings.physical == "Q7_1"
    assert study.questionnaire.participant_id(4) == "P04"
    assert len(study.sha256) == 64


def test_a_new_task_needs_only_toml(tmp_path):
    text = (ROOT / "sessions" / "study.toml").read_text() + THIRD_TASK
    study = load_study(write_study(tmp_path, text))
    shelf = study.tasks["shelf"]
    graph = build_task_graph(shelf)
    # Complete orders: B B D D S and B D B D S (dowel k after board k). By layer:
    # start | B | BB, BD | BBD, BDB | BBDD, BDBD | ...S (both end in one state).
    assert list(np.diff(graph.layer_start)) == [1, 1, 2, 2, 2, 1]
    assert is_feasible(shelf, [0, 1, 0, 1, 2])
    result = is_feasible(shelf, [0, 1, 1, 0, 2])
    assert not result and result.step == 2
    assert "repetition 2 of 'insert dowel' needs at least 2 of 'place board'" in result.reason


def test_unknown_required_action_names_the_key_path(tmp_path):
    text = (ROOT / "sessions" / "study.toml").read_text().replace(
        'requires = [{ action = "insert long bolt into main wing", count = "per_repetition" }]',
        'requires = [{ action = "insert bolt", count = "per_repetition" }]')
    with pytest.raises(InputError) as err:
        load_study(write_study(tmp_path, text))
    assert str(err.value).endswith(
        "tasks.actual.actions[4].requires[0]: unknown action 'insert bolt'")


@pytest.mark.parametrize("old, new, where", [
    ("repetitions = 4\nrequires = [{ action = \"insert main wing\" }]",
     "repetitions = 0\nrequires = [{ action = \"insert main wing\" }]",
     "tasks.actual.actions[2].repetitions"),
    ('participant_column = "Q1"', "participant_column = 1", "questionnaire.participant_column"),
    ('canonical_task = "canonical"', 'canonical_task = "warmup"', "canonical_task"),
    ('count = "per_repetition"', 'count = "some"', "tasks.actual.actions[4].requires[0].count"),
    ('name = "insert tail wing"', 'name = "insert main wing"', "tasks.actual.actions[1].name"),
])
def test_schema_errors_name_the_key(tmp_path, old, new, where):
    text = (ROOT / "sessions" / "study.toml").read_text()
    assert old in text
    with pytest.raises(InputError) as err:
        load_study(write_study(tmp_path, text.replace(old, new, 1)))
    assert err.value.where == where


def test_malformed_toml_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="not valid TOML"):
        load_study(write_study(tmp_path, "name = \n"))


def test_task_that_cannot_complete_is_rejected(tmp_path):
    text = (ROOT / "sessions" / "study.toml").read_text() + THIRD_TASK.replace(
        'requires = [{ action = "insert dowel" }]',
        'requires = [{ action = "insert dowel" }]\n# circular\n').replace(
        'repetitions = 2\nratings = { physical = "S1_1"',
        'repetitions = 2\nrequires = [{ action = "screw bracket" }]\nratings = { physical = "S1_1"')
    study = load_study(write_study(tmp_path, text))
    with pytest.raises(InputError, match="no order of actions completes the task"):
        build_task_graph(study.tasks["shelf"])
