"""`adaptive` where its design never looked: simulated studies of the fitted population.

`adaptive`'s design (particles, grid, mode; transfer/adaptive.py) was developed on the published
study, so its +3.1 points there are in-sample for the design. Here the design is frozen
(`AdaptiveConfig()` as `study reproduce --adaptive` runs it, particle seed 0; beta and sigma still
chosen leave-one-participant-out inside each study) and run on `--studies` simulated studies of
`--participants` people of the `published` population (simulate/population.py; study seeds
`--seed`, `--seed` + 1, ...). Per study s and method m, with acc[m] (P,) each participant's mean
accuracy over the actual task's steps:

    gain_s[m] = mean_p(acc[m] - acc[paper])                                          (S,)
    mean gain = mean_s gain_s;  95 % interval = mean ± t(0.975, S - 1) * sd_s / sqrt(S)
    positive  = #{s : gain_s > 0}

for `oracle`, `adaptive`, `hindsight` and `truth`: the participant's true weights predicting their
own actual demonstration, the real ceiling of fixed weights that `hindsight` estimates. With
`--data`, the same figures of the published study (one study, no interval) stand beside them.

    python -m pipeline.report.adaptive_check --studies 20 --seed 0 --workers 2 --data ../shared/study-2022

writes the table between `<!-- begin: adaptive-check -->` and `<!-- end: adaptive-check -->` of
docs/simulated-population.md (a run of the default design and population only; `--no-write`:
print only).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from pipeline.io import doc_blocks
from pipeline.io.processes import process_map
from pipeline.join import ParticipantData
from pipeline.model.errors import InputError
from pipeline.model.study import Study, load_study
from pipeline.model.tasks import build_task_graph
from pipeline.simulate import FittedPopulation, load_population, simulate_participants
from pipeline.transfer import (
    AdaptiveConfig,
    TransferConfig,
    cross_validate_adaptive,
    predict_sequence,
    state_features,
    transfer_participant,
)

BLOCK = "adaptive-check"
PAGE = Path(__file__).resolve().parents[2] / "docs" / "simulated-population.md"
REFERENCE = "paper"
COMPARED = ("oracle", "adaptive", "hindsight", "truth")
METHODS = (REFERENCE, *COMPARED)
LABELS = {"paper": "`paper`", "oracle": "`oracle`", "adaptive": "`adaptive`",
          "hindsight": "`hindsight`", "truth": "true weights"}


@dataclass(frozen=True)
class StudyAccuracy:
    """One study: method -> (P,) each participant's mean accuracy over the actual task."""

    seed: int | None  # None: the published study
    accuracy: dict[str, np.ndarray]

    def gain(self, method: str, over: str = REFERENCE) -> float:
        return float(np.mean(self.accuracy[method] - self.accuracy[over]))


@dataclass(frozen=True)
class Interval:
    mean: float
    low: float
    high: float
    positive: int  # studies with a gain > 0
    studies: int


def mean_interval(values: Sequence[float], *, level: float = 0.95) -> Interval:
    """The mean of per-study values (S,) and its t interval; S = 1: the interval is the mean."""
    from scipy.stats import t

    x = np.asarray(values, dtype=float)
    mean = float(x.mean())
    half = (float(t.ppf(0.5 + level / 2, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))
            if len(x) > 1 else 0.0)
    return Interval(mean, mean - half, mean + half, int(np.sum(x > 0)), len(x))


def check_config(*, trials: int = 1, adaptive: AdaptiveConfig | None = None) -> TransferConfig:
    """The transfer as `study reproduce --adaptive` runs it (particle seed 0), `paper` only;
    random weights (not reported here) with `trials` trials."""
    return TransferConfig(methods=(REFERENCE,), trials=trials, seed=0, oracle=True,
                          adaptive=adaptive or AdaptiveConfig())


def study_accuracy(study: Study, data: Sequence[ParticipantData], config: TransferConfig, *,
                   truth: Sequence[np.ndarray] | None = None, workers: int = 1,
                   seed: int | None = None) -> StudyAccuracy:
    """Transfer every participant (over `workers` processes; the same whatever their number),
    `adaptive` cross-validated over them; `truth` (P, 6): their true weights, scored too."""
    assert config.adaptive is not None
    results = process_map(partial(transfer_participant, study, config=config), data, workers=workers)
    results = cross_validate_adaptive(results, config.adaptive)
    accuracy = {m: np.array([r.predictions[m].mean_accuracy for r in results])
                for m in METHODS if m != "truth"}
    if truth is not None:
        actual = build_task_graph(study.actual)
        accuracy["truth"] = np.array([
            predict_sequence(actual, state_features(actual, d.actual_ratings), w,
                             d.actual_sequence).mean_accuracy for d, w in zip(data, truth, strict=True)])
    return StudyAccuracy(seed, accuracy)


def simulated_study(study: Study, *, participants: int, seed: int, population: FittedPopulation,
                    config: TransferConfig, workers: int = 1) -> StudyAccuracy:
    people = simulate_participants(study, participants, seed, population=population)
    data = [ParticipantData(p.participant, p.ratings[study.canonical_task][:, :2],
                            p.ratings[study.actual_task][:, :2], p.sequences[study.canonical_task],
                            p.sequences[study.actual_task]) for p in people]
    return study_accuracy(study, data, config, truth=[p.weights for p in people], workers=workers,
                          seed=seed)


def published_study(study: Study, data: Path, config: TransferConfig, *,
                    workers: int = 1) -> StudyAccuracy:
    from pipeline.io.layout import DEMO_FILES, QUESTIONNAIRE_FILE
    from pipeline.join import join, read_published_demonstrations, read_questionnaire

    questionnaire = read_questionnaire(data / QUESTIONNAIRE_FILE, study)
    joined = join(study, questionnaire, [
        read_published_demonstrations(data / DEMO_FILES[key], task, questionnaire.participants)
        for key, task in (("canonical", study.canonical), ("actual", study.actual))])
    people = [joined.participant(study, p) for p in joined.participants]
    return study_accuracy(study, people, config, workers=workers)


def _points(value: float) -> str:
    return f"{100 * value:+.1f}"


COLUMNS = ("method", "mean accuracy", "gain over `paper` (points)", "95 % interval of the mean gain",
           "studies with a gain > 0", "participants with a gain > 0", "published study")


def table(runs: Sequence[StudyAccuracy], published: StudyAccuracy | None = None) -> list[str]:
    """The Markdown table: per method, over the studies (a published column when given)."""
    rows = []
    for m in METHODS:
        means = mean_interval([float(r.accuracy[m].mean()) for r in runs])
        cells = [LABELS[m], f"{means.mean:.3f}"]
        if m == REFERENCE:
            cells += ["", "", "", ""]
        else:
            gain = mean_interval([r.gain(m) for r in runs])
            people = np.concatenate([r.accuracy[m] - r.accuracy[REFERENCE] for r in runs])
            cells += [_points(gain.mean), f"{_points(gain.low)} – {_points(gain.high)}",
                      f"{gain.positive} of {gain.studies}",
                      f"{int(np.sum(people > 0))} of {len(people)} ({int(np.sum(people < 0))} below)"]
        if published is None or m not in published.accuracy:
            cells.append("unknown")  # dropped below without a published study
        else:
            cells.append(f"{published.accuracy[m].mean():.3f}" if m == REFERENCE
                         else f"{published.accuracy[m].mean():.3f} ({_points(published.gain(m))})")
        rows.append(cells)
    columns = COLUMNS if published is not None else COLUMNS[:-1]
    rows = [r if published is not None else r[:-1] for r in rows]
    lines = doc_blocks.markdown_table(columns, rows)
    ceiling = mean_interval([r.gain("hindsight", "truth") for r in runs])
    lines += ["", "`adaptive` − `paper` per study (points, by study seed): " + ", ".join(
        f"{r.seed}: {_points(r.gain('adaptive'))}" for r in runs) + "."]
    lines += ["", f"`hindsight` − true weights: {_points(ceiling.mean)} points "
                  f"(95 % interval {_points(ceiling.low)} – {_points(ceiling.high)}; above the true "
                  f"weights in {ceiling.positive} of {ceiling.studies} studies)."]
    return lines


def render_block(runs: Sequence[StudyAccuracy], run: doc_blocks.RunInfo, *, participants: int,
                 published: StudyAccuracy | None = None) -> str:
    seeds = [r.seed for r in runs]
    head = (f"{len(runs)} simulated studies of {participants} participants (population "
            f"`published`, study seeds {seeds[0]}–{seeds[-1]}), `adaptive`'s design frozen "
            f"(particle seed 0), β and σ leave-one-participant-out within each study.")
    return "\n".join([*run.lines(), "", head, "", *table(runs, published)]) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m pipeline.report.adaptive_check",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--studies", type=int, default=20)
    parser.add_argument("--participants", type=int, default=19)
    parser.add_argument("--seed", type=int, default=0, help="first study's seed")
    parser.add_argument("--workers", type=int, default=1, help="processes per study")
    parser.add_argument("--trials", type=int, default=1, help="random-weight trials (not reported)")
    parser.add_argument("--data", type=Path, help="published study data: its figures beside")
    parser.add_argument("--study", type=Path, default=None)
    parser.add_argument("--page", type=Path, default=PAGE)
    parser.add_argument("--no-write", action="store_true", help="print only; leave the page as it is")
    args = parser.parse_args(argv)
    if args.studies < 1 or args.participants < 3:
        parser.error("--studies must be >= 1 and --participants >= 3 (leave-one-out needs 3)")
    study = load_study(args.study)
    config = check_config(trials=args.trials)
    try:
        if not args.no_write:  # refused now rather than after the run
            doc_blocks.read_page(args.page, BLOCK)
        published = (published_study(study, args.data, config, workers=args.workers)
                     if args.data else None)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if published is not None:
        print(f"published: adaptive {_points(published.gain('adaptive'))} points over paper",
              flush=True)
    command = doc_blocks.command_line(["python", "-m", "pipeline.report.adaptive_check"], argv)
    start, at_start = doc_blocks.now(), doc_blocks.machine()
    population = load_population()
    runs = []
    for k in range(args.studies):
        runs.append(simulated_study(study, participants=args.participants, seed=args.seed + k,
                                    population=population, config=config, workers=args.workers))
        print(f"study seed {args.seed + k}: " + ", ".join(
            f"{m} {runs[-1].accuracy[m].mean():.3f}" for m in METHODS), flush=True)
    run = doc_blocks.RunInfo(doc_blocks.date_range(start, doc_blocks.now()), at_start, command)
    body = render_block(runs, run, participants=args.participants, published=published)
    print(body)
    if not args.no_write:
        doc_blocks.write_block(args.page, BLOCK, body)
        print(f"wrote the `{BLOCK}` block of {args.page}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
