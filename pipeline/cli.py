"""Command line: argument parsing and printing only; the work happens in the stages."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import pandas as pd
from rich.console import Console
from rich.table import Table

from pipeline.errors import InputError
from pipeline.study import default_study_path, load_study

console = Console(highlight=False)

METHOD_LABELS = {
    "paper": "transferred (paper IRL)",
    "maxent": "transferred (max-ent IRL)",
    "random_actions": "random actions",
    "random_weights": "random weights",
}


def _study_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--study", type=Path, default=default_study_path(),
                        help="study declaration (default: sessions/study.toml)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pipeline", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    study = commands.add_parser("study", help="study-level jobs").add_subparsers(
        dest="study_command", required=True)
    reproduce = study.add_parser("reproduce", help="weights, predictions and statistics from "
                                 "published-layout data")
    reproduce.add_argument("--data", type=Path, required=True,
                           help="folder with survey_data.csv, canonical_demos.csv, complex_demos.csv")
    reproduce.add_argument("--out", type=Path, required=True, help="output folder (replaced whole)")
    reproduce.add_argument("--trials", type=int, default=100, help="random-weight trials")
    reproduce.add_argument("--seed", type=int, default=0, help="seed of the random-weight baseline")
    reproduce.add_argument("--truth", type=Path, help="true weights (CSV from `simulate study`) "
                           "to compare the learned ones with")
    _study_arg(reproduce)

    simulate = commands.add_parser("simulate", help="synthetic data").add_subparsers(
        dest="simulate_command", required=True)
    sim_study = simulate.add_parser("study", help="a synthetic study in the published layout")
    sim_study.add_argument("--out", type=Path, required=True)
    sim_study.add_argument("--participants", type=int, default=12)
    sim_study.add_argument("--seed", type=int, default=0)
    _study_arg(sim_study)
    return parser


def print_results(summary: pd.DataFrame, tests: pd.DataFrame, n_steps: int) -> None:
    n = int(summary.n_participants.iloc[0])
    table = Table(title=f"Next-action prediction on the actual task ({n} participants, "
                  f"{n_steps} steps)")
    table.add_column("method")
    table.add_column("mean accuracy", justify="right")
    table.add_column('"SE"¹', justify="right")
    table.add_column("SE²", justify="right")
    for row in summary.itertuples():
        table.add_row(METHOD_LABELS.get(row.method, row.method), f"{row.mean_accuracy:.3f}",
                      f"{row.se_timesteps:.3f}", f"{row.se_participants:.3f}")
    console.print(table)
    console.print("¹ as the paper printed it: std of the per-timestep means / √steps")
    console.print("² standard error over participants")
    for row in tests.itertuples():
        p = "p < 0.001" if row.p < 0.001 else f"p = {row.p:.3f}"
        console.print(f"{row.method} vs {row.baseline.replace('_', ' ')}: "
                      f"t({row.df}) = {row.t:.2f}, {p}")


def print_truth_comparison(weights: pd.DataFrame, truth_csv: Path) -> None:
    from pipeline.transfer.features import FEATURE_NAMES
    from pipeline.transfer.stats import cosine_to_truth

    try:
        truth = pd.read_csv(truth_csv)
    except (OSError, pd.errors.ParserError) as exc:
        raise InputError(truth_csv, None, f"cannot read true weights: {exc}") from None
    missing = [c for c in ("participant", *FEATURE_NAMES) if c not in truth.columns]
    if missing:
        raise InputError(truth_csv, "header", f"missing columns {missing}")
    console.print("How close the learned weights are to the true ones "
                  "(cosine similarity; weights matter only up to scale):")
    for method, group in weights.groupby("method", sort=False):
        merged = group.merge(truth, on="participant", suffixes=("", "_true"))
        cos = cosine_to_truth(merged[list(FEATURE_NAMES)].to_numpy(),
                              merged[[f"{f}_true" for f in FEATURE_NAMES]].to_numpy())
        console.print(f"  {method}: mean {cos.mean():.3f}, min {cos.min():.3f} "
                      f"over {len(cos)} participants")


def cmd_study_reproduce(args: argparse.Namespace) -> int:
    from pipeline.reproduce import reproduce
    from pipeline.transfer.stage import TransferConfig

    study = load_study(args.study)
    result = reproduce(study, args.data, args.out, TransferConfig(trials=args.trials, seed=args.seed))
    print_results(result.tables.summary, result.tables.tests, study.actual.n_steps)
    if args.truth:
        print_truth_comparison(result.tables.weights, args.truth)
    console.print(f"tables written to {result.out}/: "
                  + ", ".join(p.name for p in result.files.values()))
    return 0


def cmd_simulate_study(args: argparse.Namespace) -> int:
    from pipeline.simulate.study import simulate_study

    study = load_study(args.study)
    if args.participants < 1:
        raise InputError(None, "--participants", "expected at least 1")
    participants = simulate_study(study, args.out, args.participants, args.seed)
    console.print(f"simulated {len(participants)} participants (seed {args.seed}) into {args.out}/")
    return 0


HANDLERS = {
    ("study", "reproduce"): cmd_study_reproduce,
    ("simulate", "study"): cmd_simulate_study,
}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sub = getattr(args, f"{args.command}_command", None)
    try:
        return HANDLERS[(args.command, sub)](args)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
