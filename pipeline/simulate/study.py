"""Synthetic participants with known weights, written in the published formats.

Each participant gets 1-7 ratings and preference weights from a population
(population.py): `optimal` (uniform ratings, weights U[0.2, 1)^6, demonstrations
the greedy policy of those weights on both tasks, ties broken by the seeded
generator) or `published` (fitted to the 2022 study: effort ratings shaped like
its ones (ratings.py), Dirichlet weights and a Boltzmann chooser with a
log-normal temperature per participant). The files match the authors' release so
`study reproduce` reads them unchanged: a Qualtrics legacy export (with
placeholder identifying columns, which the reader must drop) and the
published demonstration layout.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from pipeline.io.atomic import atomic_path, staged_directory
from pipeline.io.layout import DEMO_FILES, QUESTIONNAIRE_FILE, SIMULATED_SESSIONS_DIR, TRUTH_WEIGHTS_FILE
from pipeline.io.tables import write_table
from pipeline.model.errors import InputError
from pipeline.model.names import RESERVED_RULE, is_reserved
from pipeline.model.session import Simulated
from pipeline.model.study import RATING_KINDS, AnswerSpec, Study, TaskSpec
from pipeline.model.tasks import TaskGraph, build_task_graph
from pipeline.transfer import FEATURE_NAMES, N_FEATURES, best_actions, state_features, value_iteration

if TYPE_CHECKING:
    from pipeline.simulate.population import FittedPopulation

ProgressFactory = Callable[[str], Callable[[int, int | None], None]]
WEIGHT_LOW = 0.2  # `optimal` synthetic weights are drawn from U[WEIGHT_LOW, 1)
# The API's default stays `optimal` (tests and the bundled example assert its outputs); the
# CLI's default is `published`.
API_POPULATION = "optimal"
END_LABELS = {"effort": ("No effort at all", "A lot of effort"),
              "familiarity": ("Not at all familiar", "Highly familiar")}
# Qualtrics' standard leading columns; the identifying ones get placeholder values.
LEADING_COLUMNS = [
    ("StartDate", "Start Date", "startDate"), ("EndDate", "End Date", "endDate"),
    ("Status", "Response Type", "status"), ("IPAddress", "IP Address", "ipAddress"),
    ("Progress", "Progress", "progress"), ("Duration (in seconds)", "Duration (in seconds)", "duration"),
    ("Finished", "Finished", "finished"), ("RecordedDate", "Recorded Date", "recordedDate"),
    ("ResponseId", "Response ID", "_recordId"),
    ("RecipientLastName", "Recipient Last Name", "recipientLastName"),
    ("RecipientFirstName", "Recipient First Name", "recipientFirstName"),
    ("RecipientEmail", "Recipient Email", "recipientEmail"),
    ("ExternalReference", "External Data Reference", "externalDataReference"),
    ("LocationLatitude", "Location Latitude", "locationLatitude"),
    ("LocationLongitude", "Location Longitude", "locationLongitude"),
    ("DistributionChannel", "Distribution Channel", "distributionChannel"),
    ("UserLanguage", "User Language", "userLanguage"),
]


@dataclass(frozen=True)
class SyntheticParticipant:
    participant: str
    number: int  # the questionnaire's raw User ID
    weights: np.ndarray  # (6,) true preference weights
    ratings: dict[str, np.ndarray]  # task key -> (A, 3) physical, mental, familiarity
    sequences: dict[str, tuple[int, ...]]  # task key -> demonstration
    answers: dict[str, str] = field(default_factory=dict)  # export column -> cell ([[questionnaire.answers]])
    temperature: float = 0.0  # Boltzmann temperature of the demonstrations; 0: optimal


def optimal_sequence(graph: TaskGraph, phi: np.ndarray, weights: np.ndarray,
                     *, rng: np.random.Generator) -> tuple[int, ...]:
    """Follow the greedy policy of `weights` from the start; ties at random."""
    reward = phi @ weights
    values = value_iteration(graph, reward)
    state, sequence = 0, []
    for _ in range(graph.n_steps):
        succ = graph.successor[state]
        q = np.where(succ >= 0, reward[state] + values[np.where(succ >= 0, succ, 0)], -np.inf)
        action = int(rng.choice(np.flatnonzero(best_actions(q))))
        sequence.append(action)
        state = int(succ[action])
    return tuple(sequence)


def resolve_population(population: str | FittedPopulation | None) -> FittedPopulation | None:
    """None for `optimal`, else the fitted population (by name, or as given)."""
    # imported here: `python -m pipeline.simulate.population` must not find it already imported
    from pipeline.simulate.population import load_population

    population = API_POPULATION if population is None else population
    if not isinstance(population, str):  # not isinstance(FittedPopulation): __main__ has its own
        return population
    return None if population == "optimal" else load_population(population)


def simulate_participant(study: Study, number: int, rng: np.random.Generator,
                         *, weights: np.ndarray | None = None,
                         population: str | FittedPopulation | None = None) -> SyntheticParticipant:
    """One participant: ratings, weights and demonstrations of both tasks (optimal ones, or
    Boltzmann-noisy ones with a fitted population)."""
    from pipeline.simulate.population import boltzmann_sequence

    fitted = resolve_population(population)
    participant = study.questionnaire.participant_id(number)
    if is_reserved(participant):  # it names a session, then OUT/<participant>/
        raise InputError(study.source, "questionnaire.participant_format",
                         f"{study.questionnaire.participant_format!r} makes {participant!r} of User ID "
                         f"{number}: expected {RESERVED_RULE}")
    lo, hi = study.questionnaire.scale
    temperature = 0.0
    if fitted is not None:
        drawn, temperature = fitted.draw(rng)
        weights = drawn if weights is None else weights
    elif weights is None:
        # Every feature carries some weight (none exactly 0): U[0.2, 1)^6.
        weights = WEIGHT_LOW + (1.0 - WEIGHT_LOW) * rng.random(N_FEATURES)
    weights = np.asarray(weights, dtype=float)
    ratings, sequences = {}, {}
    shaped = None if fitted is None or fitted.ratings is None else fitted.ratings.draw(rng)
    for role, key in (("canonical", study.canonical_task), ("actual", study.actual_task)):
        task = study.tasks[key]
        ratings[key] = rng.integers(lo, hi + 1, size=(task.n_actions, 3))
        if shaped is not None and fitted.ratings.covers(role, key, task.n_actions, (lo, hi)):
            ratings[key][:, :2] = shaped[role]  # effort shaped like the published; familiarity uniform
        graph = build_task_graph(task)
        phi = state_features(graph, ratings[key][:, :2])
        sequences[key] = (optimal_sequence(graph, phi, weights, rng=rng) if fitted is None
                          else boltzmann_sequence(graph, phi, weights, fitted.temperatures(temperature)[role],
                                                  rng=rng, progress_slope=fitted.progress_slope))
    # From a stream of their own (spawning leaves `rng` where it was): the ratings, weights and
    # demonstrations, of this participant and of the next ones drawn from `rng`, are those of a
    # study without answers.
    answer_rng = rng.spawn(1)[0]
    answers: dict[str, str] = {}
    for spec in study.questionnaire.answers:
        answers[spec.column] = _synthetic_answer(spec, weights, answers, answer_rng)
    return SyntheticParticipant(participant, number, weights, ratings, sequences, answers,
                                temperature=temperature)


# A factor question is answered Yes more often the more the participant's true weights
# make of it (FEATURE_NAMES: back/front physical, back/front mental, part, tool).
_FACTOR_WEIGHTS = {"physical": (0, 2), "mental": (1, 3)}


def _synthetic_answer(spec: AnswerSpec, weights: np.ndarray, earlier: dict[str, str],
                      rng: np.random.Generator) -> str:
    """A plausible cell of the export for one declared answer, in labels form."""
    if spec.kind == "likert":
        lo, hi = spec.scale
        value = int(rng.integers(max(lo, (lo + hi) // 2), hi + 1))  # the upper half: tasks alike
        label = dict(spec.labels).get(value)
        return f"{value} ({label})" if label else str(value)
    if spec.kind == "choice":
        if set(spec.choices) == {"No", "Yes"}:
            used = next((idx for key, idx in _FACTOR_WEIGHTS.items() if key in spec.name), None)
            p_yes = float(np.mean(weights[list(used)])) if used else 0.5
            return "Yes" if rng.random() < p_yes else "No"
        # the last choice ("Other", "More than ...") rarely
        p = np.array([3.0] * (len(spec.choices) - 1) + [1.0]) if len(spec.choices) > 1 else np.ones(1)
        return spec.choices[int(rng.choice(len(spec.choices), p=p / p.sum()))]
    if spec.name.endswith("_other") and not any(cell == "Other" for cell in earlier.values()):
        return ""  # "Other - Text" is only written when Other was chosen
    return f"Synthetic answer to {spec.column} ({spec.name.replace('_', ' ')})."


def synthetic_participant_rng(seed: int, number: int) -> np.random.Generator:
    """One stream per participant: a study and a single session of it agree."""
    return np.random.default_rng([seed, number])


def simulate_participants(study: Study, n: int, seed: int, *,
                          population: str | FittedPopulation | None = None) -> list[SyntheticParticipant]:
    fitted = resolve_population(population) or "optimal"  # loaded once for all of them
    return [simulate_participant(study, number, synthetic_participant_rng(seed, number),
                                 population=fitted)
            for number in range(1, n + 1)]


def _label(value: int, scale: tuple[int, int], kind: str) -> str:
    """Qualtrics writes the scale's ends as labels: '1 (No effort at all)'."""
    low, high = END_LABELS[kind]
    if value == scale[0]:
        return f"{value} ({low})"
    if value == scale[1]:
        return f"{value} ({high})"
    return str(value)


def _export_columns(study: Study) -> list[tuple[str, str, str]]:
    """(column id, question text, ImportId) of every mapped column, in a stable order."""
    columns = [(study.questionnaire.participant_column, "User ID", "QID_USER_TEXT")]
    for _, action, kind, column in study.rating_columns():
        effort = "effort " if kind != "familiarity" else ""
        text = f"How would you rate the {kind} {effort}(on a scale of 1-7) - {action.name}"
        columns.append((column, text, f"QID_{column}"))
    for column, task_key in study.questionnaire.explanations:
        columns.append((column, f"Explain why you performed the {task_key} task in this order",
                        f"QID_{column}_TEXT"))
    for spec in study.questionnaire.answers:
        columns.append((spec.column, spec.description or spec.name, f"QID_{spec.column}"))
    seen: set[str] = set()
    return [c for c in columns if not (c[0] in seen or seen.add(c[0]))]


def _cell(study: Study, person: SyntheticParticipant, column: str) -> str:
    if column == study.questionnaire.participant_column:
        return str(person.number)
    for task, action, kind, mapped in study.rating_columns():
        if mapped == column:
            value = int(person.ratings[task.key][action.id, RATING_KINDS.index(kind)])
            label_kind = "familiarity" if kind == "familiarity" else "effort"
            return _label(value, study.questionnaire.scale, label_kind)
    for explained, task_key in study.questionnaire.explanations:
        if explained == column:
            return f"I preferred this order for the {task_key} task (synthetic)."
    return person.answers.get(column, "")


def write_qualtrics_export(path: Path, study: Study,
                           participants: Sequence[SyntheticParticipant]) -> None:
    """A Qualtrics legacy CSV export: column ids, question texts, ImportIds, then one row each."""
    mapped = _export_columns(study)
    with atomic_path(path) as tmp, tmp.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow([c[0] for c in LEADING_COLUMNS] + [c[0] for c in mapped])
        writer.writerow([c[1] for c in LEADING_COLUMNS] + [c[1] for c in mapped])
        writer.writerow([json.dumps({"ImportId": c[2]}, separators=(",", ":"))
                         for c in LEADING_COLUMNS + mapped])
        for person in participants:
            leading = {
                "StartDate": "1/1/2026 10:00", "EndDate": "1/1/2026 11:00", "Status": "IP Address",
                "IPAddress": f"192.0.2.{person.number}", "Progress": "100",
                "Duration (in seconds)": "3600", "Finished": "TRUE",
                "RecordedDate": "1/1/2026 11:00", "ResponseId": f"R_synthetic{person.number:04d}",
                "RecipientLastName": "Doe", "RecipientFirstName": f"Person{person.number}",
                "RecipientEmail": f"person{person.number}@example.invalid",
                "ExternalReference": f"ext-{person.number}", "LocationLatitude": "34.0224",
                "LocationLongitude": "-118.2851", "DistributionChannel": "anonymous",
                "UserLanguage": "EN",
            }
            writer.writerow([leading[c[0]] for c in LEADING_COLUMNS]
                            + [_cell(study, person, c[0]) for c in mapped])


def write_published_demos(path: Path, task: TaskSpec,
                          participants: Sequence[SyntheticParticipant]) -> None:
    """Rows = steps, columns = participants in questionnaire order."""
    with atomic_path(path) as tmp, tmp.open("w", newline="") as handle:
        writer = csv.writer(handle)
        for step in range(task.n_steps):
            writer.writerow([p.sequences[task.key][step] for p in participants])


def truth_table(participants: Sequence[SyntheticParticipant]) -> pd.DataFrame:
    return pd.DataFrame([{"participant": p.participant,
                          **dict(zip(FEATURE_NAMES, map(float, p.weights), strict=True))}
                         for p in participants])


def simulate_study(study: Study, out_dir: str | Path, n_participants: int,
                   *, seed: int, video: Simulated | None = None,
                   progress: ProgressFactory | None = None,
                   population: str | FittedPopulation | None = None) -> list[SyntheticParticipant]:
    """Write a synthetic study in the published layout, plus the true weights; with `video`,
    every participant's session too (OUT/sessions/<P>/). The folder is replaced whole, when it
    is new, empty or made by the pipeline (pipeline/io/outputs.py)."""
    participants = simulate_participants(study, n_participants, seed, population=population)
    with staged_directory(out_dir, command="simulate study", inputs=[study.source]) as staging:
        write_qualtrics_export(staging / QUESTIONNAIRE_FILE, study, participants)
        for key, name in DEMO_FILES.items():
            write_published_demos(staging / name, study.tasks[getattr(study, f"{key}_task")],
                                  participants)
        truth = truth_table(participants)
        with atomic_path(staging / TRUTH_WEIGHTS_FILE) as tmp:
            truth.to_csv(tmp, index=False)
        write_table(truth.assign(method="truth", iterations=0, converged=True)
                    [["participant", "method", *FEATURE_NAMES, "iterations", "converged"]],
                    "weights", staging / "truth_weights.parquet")
        if video is not None:
            from pipeline.simulate.session import render_session

            for person in participants:
                render_session(study, staging / SIMULATED_SESSIONS_DIR / person.participant, person,
                               simulated=video, progress=progress)
    return participants
