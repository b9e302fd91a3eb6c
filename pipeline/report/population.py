"""Does the fitted population behave like the published study? Simulated studies against it.

For each method (`paper`, `maxent`, random weights, random actions): the published per-step mean
accuracy over the 19 participants, and the per-step mean of each of `--studies` simulated studies
of as many participants (simulate/population.py's `published` population, seeds 0..S-1), run
through the transfer stage's own per-participant function in memory (no files). Written:
docs/figures/simulated-population.{png,svg} and the Markdown table of docs/simulated-population.md.

    python -m pipeline.report.population --data ../shared/study-2022 --studies 20 --trials 20
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.join import ParticipantData
from pipeline.model.study import Study, load_study
from pipeline.simulate import FittedPopulation, load_population, simulate_participants
from pipeline.transfer import TransferConfig, transfer_participant

METHODS = ("paper", "maxent", "random_weights", "random_actions")
LABELS = {"paper": "paper", "maxent": "maxent", "random_weights": "random weights",
          "random_actions": "random actions"}


@dataclass(frozen=True)
class Comparison:
    published: dict[str, np.ndarray]  # method -> (19, T) per participant and step
    simulated: dict[str, np.ndarray]  # method -> (S, T) per study: mean over its participants
    simulated_means: dict[str, np.ndarray]  # method -> (S,) per study: overall mean


def accuracy_matrix(study: Study, people: Sequence[ParticipantData],
                    config: TransferConfig) -> dict[str, np.ndarray]:
    """method -> (participants, T) per-step accuracy."""
    results = [transfer_participant(study, d, config) for d in people]
    return {m: np.stack([r.predictions[m].accuracy for r in results]) for m in METHODS
            if m in results[0].predictions}


def simulated_study(study: Study, n: int, seed: int, population: FittedPopulation,
                    config: TransferConfig) -> dict[str, np.ndarray]:
    people = simulate_participants(study, n, seed, population=population)
    data = [ParticipantData(p.participant, p.ratings[study.canonical_task][:, :2],
                            p.ratings[study.actual_task][:, :2], p.sequences[study.canonical_task],
                            p.sequences[study.actual_task]) for p in people]
    return accuracy_matrix(study, data, config)


def compare(study: Study, published: Sequence[ParticipantData], *, studies: int, trials: int,
            population: FittedPopulation, first_seed: int = 0) -> Comparison:
    config = TransferConfig(oracle=False, trials=trials)
    real = accuracy_matrix(study, published, TransferConfig(oracle=False))
    runs = [simulated_study(study, len(published), first_seed + s, population, config)
            for s in range(studies)]
    return Comparison(real, {m: np.stack([r[m].mean(axis=0) for r in runs]) for m in METHODS},
                      {m: np.array([r[m].mean() for r in runs]) for m in METHODS})


def table(c: Comparison) -> tuple[str, bool]:
    """The Markdown table, and whether every target holds."""
    lines = ["| method | published mean (95 % interval) | simulated mean (95 % of studies) | "
             "simulated mean inside? | published steps inside the simulated band |",
             "|---|---|---|---|---|"]
    ok = True
    for m in METHODS:
        per_person = c.published[m].mean(axis=1)
        mean, half = per_person.mean(), 1.96 * per_person.std(ddof=1) / np.sqrt(len(per_person))
        sim = c.simulated_means[m]
        lo, hi = np.percentile(sim, [2.5, 97.5])
        inside = bool(abs(sim.mean() - mean) <= half)
        band_lo, band_hi = np.percentile(c.simulated[m], [2.5, 97.5], axis=0)
        profile = c.published[m].mean(axis=0)
        steps = int(np.sum((profile >= band_lo - 1e-9) & (profile <= band_hi + 1e-9)))
        ok &= inside and (m == "maxent" or steps >= len(profile) - 2)
        lines.append(f"| {LABELS[m]} | {mean:.3f} ({mean - half:.3f} – {mean + half:.3f}) | "
                     f"{sim.mean():.3f} ({lo:.3f} – {hi:.3f}) | {'yes' if inside else 'no'} | "
                     f"{steps} of {len(profile)} |")
    return "\n".join(lines) + "\n", ok


def figure(c: Comparison, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METHODS), figsize=(14, 3.6), sharey=True)
    for ax, m in zip(axes, METHODS, strict=True):
        steps = np.arange(c.published[m].shape[1])
        lo, hi = np.percentile(c.simulated[m], [2.5, 97.5], axis=0)
        ax.fill_between(steps, lo, hi, color="tab:blue", alpha=0.25, label="simulated 95 %")
        ax.plot(steps, c.simulated[m].mean(axis=0), color="tab:blue", label="simulated mean")
        real = c.published[m]
        se = real.std(axis=0, ddof=1) / np.sqrt(len(real))
        ax.errorbar(steps, real.mean(axis=0), yerr=1.96 * se, fmt="o", ms=3, color="black",
                    capsize=2, label="published ± 1.96 SE")
        ax.set_title(LABELS[m])
        ax.set_xlabel("step")
    axes[0].set_ylabel("mean accuracy")
    axes[0].legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "simulated-population.png", out / "simulated-population.svg"]
    for path in paths:
        fig.savefig(path, dpi=110, metadata={"Date": None} if path.suffix == ".svg" else None)
    plt.close(fig)
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.report.population")
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--study", type=Path, default=None)
    parser.add_argument("--studies", type=int, default=20)
    parser.add_argument("--trials", type=int, default=20, help="random-weight trials per participant")
    parser.add_argument("--first-seed", type=int, default=0, help="first simulated study's seed")
    parser.add_argument("--figures", type=Path, default=Path("docs/figures"))
    args = parser.parse_args(argv)
    study = load_study(args.study)
    from pipeline.io.layout import DEMO_FILES, QUESTIONNAIRE_FILE
    from pipeline.join import join, read_published_demonstrations, read_questionnaire

    questionnaire = read_questionnaire(args.data / QUESTIONNAIRE_FILE, study)
    joined = join(study, questionnaire, [
        read_published_demonstrations(args.data / DEMO_FILES[key], task, questionnaire.participants)
        for key, task in (("canonical", study.canonical), ("actual", study.actual))])
    published = [joined.participant(study, p) for p in joined.participants]
    start = time.perf_counter()
    c = compare(study, published, studies=args.studies, trials=args.trials,
                population=load_population(), first_seed=args.first_seed)
    text, ok = table(c)
    print(text)
    print(f"targets {'met' if ok else 'NOT met'}; {args.studies} studies of {len(published)} in "
          f"{time.perf_counter() - start:.0f} s")
    for path in figure(c, args.figures):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
