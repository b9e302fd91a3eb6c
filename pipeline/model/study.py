"""The study declaration (`sessions/study.toml`): load, validate, typed config."""

from __future__ import annotations

import dataclasses
import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.model.detector import DetectorConfig, parse_detector
from pipeline.model.errors import InputError
from pipeline.model.inputs import read_regular
from pipeline.model.names import NAME_RULE, check_name, is_name
from pipeline.model.rig import Rig, parse_rig
from pipeline.model.schemas import validate
from pipeline.model.tomlfile import loads_toml


@dataclass(frozen=True)
class Requirement:
    """A precondition on another action of the same task.

    `per_repetition=False`: every repetition of `action` must be done.
    `per_repetition=True`: the k-th repetition needs at least k of `action`.
    """

    action: int
    per_repetition: bool = False


RATING_KINDS = ("physical", "mental", "familiarity")


@dataclass(frozen=True)
class RatingColumns:
    """Questionnaire export columns holding one action's ratings."""

    physical: str
    mental: str
    familiarity: str | None = None


@dataclass(frozen=True)
class ActionSpec:
    id: int
    name: str
    part: str
    tool: str | None
    repetitions: int
    requires: tuple[Requirement, ...]
    ratings: RatingColumns | None


@dataclass(frozen=True)
class TaskSpec:
    key: str
    title: str
    actions: tuple[ActionSpec, ...]

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def n_steps(self) -> int:
        """Length of every complete demonstration."""
        return sum(a.repetitions for a in self.actions)

    def resolve_action(self, token: str | int) -> int | None:
        """An action id from its id (int or digits) or its exact name; None if unknown."""
        if isinstance(token, int) or re.fullmatch(r"[0-9]+", token.strip()):  # ASCII digits only
            index = int(token)
            return index if 0 <= index < self.n_actions else None
        wanted = token.strip().casefold()
        for action in self.actions:
            if action.name.casefold() == wanted:
                return action.id
        return None


ANSWER_KINDS = ("likert", "choice", "text")


@dataclass(frozen=True)
class AnswerSpec:
    """One column of participants.parquet: an export column, its stable name and its type."""

    column: str  # the Qualtrics export column id, e.g. Q10_1
    name: str  # snake_case, e.g. canonical_factor_physical_effort
    kind: str  # likert | choice | text
    task: str | None = None
    description: str = ""
    scale: tuple[int, int] = (1, 7)  # likert
    labels: tuple[tuple[int, str], ...] = ()  # likert: the labelled points, e.g. (1, "Not at all")
    choices: tuple[str, ...] = ()  # choice, in their declared (ordered) order
    codes: tuple[int, ...] = ()  # choice: Qualtrics' numeric values of `choices`, for a values export


COMPARISON_FIGURES = ("factors", "similarity")
ACCURACY_MEASURE = "accuracy"  # a participant's mean next-action accuracy on the actual task


@dataclass(frozen=True)
class ComparisonSpec:
    """`[[questionnaire.comparisons]]`: answers set against measures in one figure, a panel per
    (answer, measure): a learned weight's feature (e.g. `front_physical`) or `accuracy`."""

    figure: str  # factors | similarity
    answers: tuple[str, ...]  # names of likert or choice answers
    against: tuple[str, ...]


@dataclass(frozen=True)
class QuestionnaireSpec:
    participant_column: str
    participant_format: str = "P{:02d}"
    scale: tuple[int, int] = (1, 7)
    identifying_columns: tuple[str, ...] = ()
    explanations: tuple[tuple[str, str], ...] = ()  # (column, task key)
    administrative_columns: tuple[str, ...] = ()
    answers: tuple[AnswerSpec, ...] = ()
    comparisons: tuple[ComparisonSpec, ...] = ()

    def participant_id(self, raw: int) -> str:
        return self.participant_format.format(raw)


@dataclass(frozen=True)
class AdaptiveHyperparameters:
    """`[adaptive]`: fixed hyperparameters of the `adaptive` method for single sessions
    (a study chooses its own by cross-validation)."""

    temperature: float
    prior_width: float


@dataclass(frozen=True)
class Study:
    name: str
    canonical_task: str
    actual_task: str
    questionnaire: QuestionnaireSpec
    tasks: dict[str, TaskSpec]
    rig: Rig | None = None
    detector: DetectorConfig = DetectorConfig()
    adaptive: AdaptiveHyperparameters | None = None
    source: Path | None = None
    sha256: str = ""

    def require_rig(self) -> Rig:
        """The recording contract, for the video stages; InputError when the study has none."""
        if self.rig is None:
            raise InputError(self.source or "study.toml", "rig", "missing [rig] table (the video "
                             "stages need the recording contract)")
        return self.rig

    def rating_columns(self) -> list[tuple[TaskSpec, ActionSpec, str, str]]:
        """(task, action, kind, export column) of every mapped rating; kind is
        physical, mental or familiarity."""
        return [(task, action, kind, column)
                for task in self.tasks.values() for action in task.actions if action.ratings
                for kind in RATING_KINDS
                if (column := getattr(action.ratings, kind)) is not None]

    @property
    def canonical(self) -> TaskSpec:
        return self.tasks[self.canonical_task]

    @property
    def actual(self) -> TaskSpec:
        return self.tasks[self.actual_task]


STUDY_FILE = "study.toml"


def default_study_path() -> Path:
    """The published study's declaration, the default study: the copy packed into the wheel,
    or `sessions/study.toml` of the source tree (the one source both come from)."""
    packed = Path(__file__).resolve().parent.parent / "_data" / STUDY_FILE
    if packed.is_file():
        return packed
    return Path(__file__).resolve().parents[2] / "sessions" / STUDY_FILE


def example_session_path() -> Path:
    """The example session's manifest (`sessions/example/session.toml`), packed or in the source tree."""
    packed = Path(__file__).resolve().parent.parent / "_data" / "example" / "session.toml"
    if packed.is_file():
        return packed
    return Path(__file__).resolve().parents[2] / "sessions" / "example" / "session.toml"


@dataclass(frozen=True)
class StudyChoice:
    """Which study declaration a command uses, and why (`-v` prints it)."""

    path: Path
    reason: str  # "--study", "found in or above FOLDER", "the packaged default"

    def line(self) -> str:
        return f"study: {self.path} ({self.reason})"


def find_study(start: str | Path | None = None, *, given: str | Path | None = None) -> StudyChoice:
    """The study a command uses, found the way git finds `.git`: `given` (`--study`), else the
    first `study.toml` in `start` (a session folder, or its session.toml; default: the current
    folder) or a folder above it, else the published study's packaged declaration."""
    if given is not None:
        return StudyChoice(Path(given), "--study")
    named = folder = Path(start) if start is not None else Path(".")
    if folder.is_file() or (folder.suffix == ".toml" and not folder.is_dir()):  # a session.toml
        folder = folder.parent
    while not folder.exists() and folder != folder.parent:  # a folder yet to be made: its nearest parent
        folder = folder.parent
    here = folder.resolve()
    for candidate in (here, *here.parents):
        found = candidate / STUDY_FILE
        if found.is_file():
            return StudyChoice(_relative_if_below_cwd(found), f"found from {named}")
    return StudyChoice(default_study_path(), "the packaged default")


def _relative_if_below_cwd(path: Path) -> Path:
    """`sessions/study.toml` rather than `/home/.../sessions/study.toml` in messages and hints."""
    try:
        return path.relative_to(Path.cwd().resolve())
    except ValueError:
        return path


def load_study(path: str | Path | None = None) -> Study:
    """Read and validate a study declaration; raises InputError naming the key."""
    path = Path(path) if path is not None else find_study().path
    try:
        data = read_regular(path)
    except OSError as exc:
        raise InputError(path, None, f"cannot read study file ({exc.strerror})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(path, None, f"not valid TOML: {exc}") from None
    document = loads_toml(text, path)
    return dataclasses.replace(parse_study(document, path), source=path,
                               sha256=hashlib.sha256(data).hexdigest())


def parse_study(document: dict[str, Any], path: str | Path = "study.toml") -> Study:
    """Validate a parsed study document (schema first, then cross-references): the tasks,
    the questionnaire mapping, the rig (when present) and the detector's parameters."""
    validate(document, "study.schema.json", path)
    tasks = {check_name(key, file=path, where="tasks", what="task key"): _parse_task(key, spec, path)
             for key, spec in document["tasks"].items()}
    for role in ("canonical_task", "actual_task"):
        if document[role] not in tasks:
            raise InputError(path, role, f"unknown task '{document[role]}' (tasks: {sorted(tasks)})")
    q = document["questionnaire"]
    explanations = []
    for i, item in enumerate(q.get("explanations", [])):
        if item["task"] not in tasks:
            raise InputError(path, f"questionnaire.explanations[{i}].task",
                             f"unknown task '{item['task']}'")
        explanations.append((item["column"], item["task"]))
    lo, hi = tuple(q.get("scale", [1, 7]))
    if lo >= hi:  # before the answers, whose likert scale defaults to this one
        raise InputError(path, "questionnaire.scale", f"expected [low, high] with low < high, got {[lo, hi]}")
    questionnaire = QuestionnaireSpec(
        participant_column=q["participant_column"],
        participant_format=q.get("participant_format", "P{:02d}"),
        scale=tuple(q.get("scale", [1, 7])),  # type: ignore[arg-type]
        identifying_columns=tuple(q.get("identifying_columns", [])),
        explanations=tuple(explanations),
        administrative_columns=tuple(q.get("administrative_columns", [])),
        answers=_parse_answers(q, tasks, tuple(q.get("scale", [1, 7])), path),  # type: ignore[arg-type]
    )
    questionnaire = dataclasses.replace(questionnaire, comparisons=_parse_comparisons(
        q, questionnaire.answers, path))
    _check_participant_format(questionnaire.participant_format, path)
    adaptive = document.get("adaptive")
    return Study(
        name=document["name"],
        canonical_task=document["canonical_task"],
        actual_task=document["actual_task"],
        questionnaire=questionnaire,
        tasks=tasks,
        rig=parse_rig(document, tasks, path) if "rig" in document else None,
        detector=parse_detector(document, path),
        adaptive=AdaptiveHyperparameters(float(adaptive["temperature"]), float(adaptive["prior_width"]))
        if adaptive else None,
    )


def _parse_answers(q: dict[str, Any], tasks: dict[str, TaskSpec], scale: tuple[int, int],
                   path: str | Path) -> tuple[AnswerSpec, ...]:
    """`[[questionnaire.answers]]`: unique names and columns, a task's answers named after it,
    choices with as many distinct codes."""
    answers: list[AnswerSpec] = []
    names: set[str] = {"participant"}
    taken = {q["participant_column"], *q.get("identifying_columns", []),
             *q.get("administrative_columns", [])}
    columns: set[str] = set()
    for i, item in enumerate(q.get("answers", [])):
        where = f"questionnaire.answers[{i}]"
        name, column, kind, task = item["name"], item["column"], item["kind"], item.get("task")
        if name in names:
            raise InputError(path, f"{where}.name", f"duplicate answer name '{name}'")
        if column in taken:  # an identifying column never becomes an answer
            raise InputError(path, f"{where}.column", f"column '{column}' is already the participant "
                             "column, identifying or administrative")
        if column in columns:
            raise InputError(path, f"{where}.column", f"column '{column}' is declared twice")
        if task is not None:
            if task not in tasks:
                raise InputError(path, f"{where}.task", f"unknown task '{task}'")
            if not name.startswith(f"{task}_"):  # the blocks repeat their questions
                raise InputError(path, f"{where}.name", f"'{name}' answers task '{task}': expected "
                                 f"a name starting with '{task}_'")
        choices = tuple(item.get("choices", ()))
        codes = tuple(item.get("codes", ()))
        if kind == "choice":
            if not choices or len(set(choices)) != len(choices):
                raise InputError(path, f"{where}.choices", "expected distinct choices")
            if codes and (len(codes) != len(choices) or len(set(codes)) != len(codes)):
                raise InputError(path, f"{where}.codes",
                                 f"expected {len(choices)} distinct codes, one per choice")
        elif choices or codes:
            raise InputError(path, f"{where}.choices", f"choices and codes are for kind 'choice', "
                             f"not '{kind}'")
        lo, hi = tuple(item.get("scale", scale))
        if lo >= hi:
            raise InputError(path, f"{where}.scale", f"expected [low, high] with low < high, got {[lo, hi]}")
        labels = []
        for point, label in item.get("labels", {}).items():
            if not re.fullmatch(r"-?[0-9]+", point) or not lo <= int(point) <= hi:
                raise InputError(path, f"{where}.labels", f"'{point}' is no point of the scale {lo}-{hi}")
            labels.append((int(point), label))
        names.add(name)
        columns.add(column)
        answers.append(AnswerSpec(column=column, name=name, kind=kind, task=task,
                                  description=item.get("description", ""), scale=(lo, hi),
                                  labels=tuple(sorted(labels)), choices=choices, codes=codes))
    return tuple(answers)


def _parse_comparisons(q: dict[str, Any], answers: tuple[AnswerSpec, ...],
                       path: str | Path) -> tuple[ComparisonSpec, ...]:
    """`[[questionnaire.comparisons]]`: every answer named is a likert or choice answer (a
    ranked one: Spearman's rho needs an order). The measures are checked against the tables
    the figure is drawn from (the weights' features are the transfer's, not the study's)."""
    kinds = {a.name: a.kind for a in answers}
    found = []
    for i, item in enumerate(q.get("comparisons", [])):
        for j, name in enumerate(item["answers"]):
            if kinds.get(name) not in ("likert", "choice"):
                what = f"a {kinds[name]} answer" if name in kinds else "no answer declared"
                raise InputError(path, f"questionnaire.comparisons[{i}].answers[{j}]",
                                 f"'{name}' is {what}: expected the name of a likert or choice "
                                 "answer of [[questionnaire.answers]]")
        found.append(ComparisonSpec(item["figure"], tuple(item["answers"]), tuple(item["against"])))
    return tuple(found)


def _check_participant_format(fmt: str, path: str | Path) -> None:
    """Participant ids become folder names: what the format makes of a User ID must be a name."""
    where = "questionnaire.participant_format"
    for number in (0, 7, 123456):
        try:
            made = fmt.format(number)
        except (ValueError, IndexError, KeyError, TypeError) as exc:
            raise InputError(path, where, f"{fmt!r} cannot format a User ID: {exc}") from None
        if not is_name(made):
            raise InputError(path, where, f"{fmt!r} makes {made!r} of User ID {number}: expected "
                             f"{NAME_RULE}")


def _parse_task(key: str, spec: dict[str, Any], path: str | Path) -> TaskSpec:
    where = f"tasks.{key}.actions"
    raw_actions = spec["actions"]
    names: dict[str, int] = {}
    for i, action in enumerate(raw_actions):
        if action["id"] != i:
            raise InputError(path, f"{where}[{i}].id",
                             f"expected ids 0, 1, 2, ... in order; got {action['id']} at position {i}")
        if action["name"] in names:
            raise InputError(path, f"{where}[{i}].name", f"duplicate action name '{action['name']}'")
        names[action["name"]] = i

    actions = []
    for i, action in enumerate(raw_actions):
        requires = []
        for j, req in enumerate(action.get("requires", [])):
            target = names.get(req["action"])
            if target is None:
                raise InputError(path, f"{where}[{i}].requires[{j}]", f"unknown action '{req['action']}'")
            if target == i:
                raise InputError(path, f"{where}[{i}].requires[{j}]", "an action cannot require itself")
            requires.append(Requirement(target, req.get("count", "all") == "per_repetition"))
        ratings = action.get("ratings")
        actions.append(ActionSpec(
            id=i,
            name=action["name"],
            part=action["part"],
            tool=action.get("tool"),
            repetitions=action.get("repetitions", 1),
            requires=tuple(requires),
            ratings=RatingColumns(ratings["physical"], ratings["mental"], ratings.get("familiarity"))
            if ratings else None,
        ))
    return TaskSpec(key=key, title=spec.get("title", key), actions=tuple(actions))
