"""The transfer stage's `features` table: the features of each state a demonstration reaches."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.io.tables import table_schema
from pipeline.jobs.reproduce import QUESTIONNAIRE_FILE, load_published_study, locate_inputs
from pipeline.join import join
from pipeline.join.questionnaire import Questionnaire, read_questionnaire
from pipeline.model.study import Study
from pipeline.model.tasks import build_task_graph
from pipeline.simulate.study import simulate_study
from pipeline.transfer.features import FEATURE_NAMES, state_features
from pipeline.transfer.stage import TransferConfig, transfer_study


@pytest.fixture(scope="module")
def transferred(study: Study, tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("features")
    simulate_study(study, root, 3, seed=1)
    joined = load_published_study(study, locate_inputs(root))
    return joined, transfer_study(study, joined, TransferConfig(trials=2))


def test_rows_are_the_features_of_the_visited_states(study: Study, transferred) -> None:
    joined, tables = transferred
    features = tables.features
    assert list(features.columns) == table_schema("features").names
    assert len(features) == len(joined.participants) * (study.canonical.n_steps + study.actual.n_steps)
    for participant in joined.participants:
        data = joined.participant(study, participant)
        for task, ratings, sequence in ((study.canonical, data.canonical_ratings, data.canonical_sequence),
                                        (study.actual, data.actual_ratings, data.actual_sequence)):
            graph = build_task_graph(task)
            phi = state_features(graph, ratings)[graph.path(sequence)[1:]]
            rows = features[(features.participant == participant) & (features.task == task.key)]
            assert rows.step.tolist() == list(range(task.n_steps))
            assert rows.action_id.tolist() == list(sequence)
            assert np.allclose(rows[list(FEATURE_NAMES)].to_numpy(), phi)
            # By hand: the first step has no previous action, so no same part and no same tool.
            first = rows.iloc[0]
            assert first.same_part == 0.0 and first.same_tool == 0.0 and first.back_physical > 0


def test_features_follow_the_ratings(study: Study, tmp_path) -> None:
    """A participant who rated differently gets other features for the same demonstration."""
    simulate_study(study, tmp_path, 1, seed=4)
    base = load_published_study(study, locate_inputs(tmp_path))
    survey = tmp_path / QUESTIONNAIRE_FILE
    questionnaire = read_questionnaire(survey, study)
    ratings = questionnaire.ratings.copy()
    ratings[["physical", "mental"]] = 8 - ratings[["physical", "mental"]]  # flip the 1-7 scale
    flipped = join(study, Questionnaire(questionnaire.participants, ratings, questionnaire.explanations,
                                        questionnaire.source),
                   [base.demonstrations[base.demonstrations.task == t] for t in ("canonical", "actual")])
    a = transfer_study(study, base, TransferConfig(trials=1)).features
    b = transfer_study(study, flipped, TransferConfig(trials=1)).features
    pd.testing.assert_frame_equal(a[["participant", "task", "step", "action_id"]],
                                  b[["participant", "task", "step", "action_id"]])
    assert not np.allclose(a[["back_physical", "front_mental"]], b[["back_physical", "front_mental"]])
