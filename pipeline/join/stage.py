"""The join stage: questionnaire ratings + demonstrations -> per-participant inputs."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.join.questionnaire import Questionnaire
from pipeline.model.errors import InputError
from pipeline.model.study import Study, TaskSpec


@dataclass(frozen=True)
class ParticipantData:
    """What the transfer stage needs of one participant."""

    participant: str
    canonical_ratings: np.ndarray  # (A_canonical, 2) physical, mental
    actual_ratings: np.ndarray  # (A_actual, 2)
    canonical_sequence: tuple[int, ...]
    actual_sequence: tuple[int, ...]


@dataclass(frozen=True)
class JoinedStudy:
    participants: tuple[str, ...]
    ratings: pd.DataFrame
    explanations: pd.DataFrame
    demonstrations: pd.DataFrame
    answers: pa.Table | None = None  # participants.parquet (None: not read, e.g. a study's re-transfer)

    def participant(self, study: Study, participant: str) -> ParticipantData:
        return ParticipantData(
            participant,
            _ratings_matrix(self.ratings, study.canonical, participant),
            _ratings_matrix(self.ratings, study.actual, participant),
            _sequence(self.demonstrations, study.canonical, participant),
            _sequence(self.demonstrations, study.actual, participant),
        )


def _ratings_matrix(ratings: pd.DataFrame, task: TaskSpec, participant: str) -> np.ndarray:
    rows = ratings[(ratings.participant == participant) & (ratings.task == task.key)]
    rows = rows.sort_values("action_id")
    return rows[["physical", "mental"]].to_numpy(dtype=float)


def _sequence(demos: pd.DataFrame, task: TaskSpec, participant: str) -> tuple[int, ...]:
    rows = demos[(demos.participant == participant) & (demos.task == task.key)]
    return tuple(int(a) for a in rows.sort_values("step").action_id)


def join(study: Study, questionnaire: Questionnaire,
         demonstrations: Sequence[pd.DataFrame]) -> JoinedStudy:
    """Keep the participants who have ratings and both demonstrations, in survey order.

    A demonstration without ratings is an error (its features cannot be computed).
    """
    demos = pd.concat(demonstrations, ignore_index=True)
    rated = set(questionnaire.participants)
    for participant in demos.participant.unique():
        if participant not in rated:
            raise InputError(questionnaire.source, f"participant {participant}",
                             "has a demonstration but no row in the questionnaire")
    participants = tuple(
        p for p in questionnaire.participants
        if all(((demos.participant == p) & (demos.task == t)).any()
               for t in (study.canonical_task, study.actual_task)))
    keep = questionnaire.ratings.participant.isin(participants)
    return JoinedStudy(
        participants=participants,
        ratings=questionnaire.ratings[keep].reset_index(drop=True),
        explanations=questionnaire.explanations[
            questionnaire.explanations.participant.isin(participants)].reset_index(drop=True),
        demonstrations=demos[demos.participant.isin(participants)].reset_index(drop=True),
        answers=None if questionnaire.answers is None else questionnaire.answers.filter(
            pc.is_in(questionnaire.answers.column("participant"),
                     value_set=pa.array(participants, pa.string()))),
    )
