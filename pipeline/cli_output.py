"""What the `pipeline` commands print: the console, tables (rich on a terminal, else plain
rows), results, outcomes, progress bars, notes and commands to paste.

Imported by every command, `pipeline query` included: rich only at the top; the stage
packages a printer needs (pandas, jobs, transfer) are imported when it runs.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

if TYPE_CHECKING:
    import pandas as pd

    from pipeline.jobs import (
        ClusterInfo,
        Outcome,
        ProgressFactory,
        SessionRun,
        StatusReport,
        StudyProgress,
        TruthComparison,
    )
    from pipeline.model.session import Session
    from pipeline.model.study import Study

# markup=False: a message is printed as it is, whatever text it carries (`[adaptive]` of the study
# file, `[red]` in a file name or an error); the few styled words are Text with a style.
console = Console(highlight=False, markup=False)

# --format of the command being run: "auto" draws rich tables on a terminal and prints plain
# rows elsewhere; "tsv" and "md" choose.
table_format = "auto"


def configure(*, quiet: bool, fmt: str) -> None:
    """How the command being run prints: `--quiet`, whole lines off a terminal, `--format`."""
    global table_format
    console.quiet = quiet
    console.soft_wrap = not console.is_terminal  # a pipe or a file gets whole lines
    table_format = fmt


def styled(style: str, word: str, rest: str = "") -> Text:
    """`word` in `style`, then `rest` as it is (never read as markup)."""
    return Text.assemble((word, style), rest)


def print_note(text: str) -> None:
    console.print(styled("yellow", "note:", f" {text}"), soft_wrap=True)


def _cell(value: object) -> str:
    plain = value.plain if isinstance(value, Text) else str(value)
    return " ".join(plain.split("\n")).replace("\t", " ")


def print_table(table: Table) -> None:
    """A table as rich draws it on a terminal; elsewhere (or with --format tsv|md) plain rows,
    never wrapped: tab-separated, or Markdown. The title comes before, the caption after."""
    fmt = table_format if table_format != "auto" else "rich" if console.is_terminal else "tsv"
    if fmt == "rich":
        console.print(table)
        return
    header = [_cell(c.header) for c in table.columns]
    rows = list(zip(*([_cell(v) for v in c.cells] for c in table.columns), strict=True))
    if fmt == "md":
        def line(cells: Sequence[str]) -> str:
            return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"
        lines = [line(header), line(["---"] * len(header)), *(line(r) for r in rows)]
        if table.title:
            lines = [f"**{_cell(table.title)}**", "", *lines]
    else:
        lines = ["\t".join(header), *("\t".join(r) for r in rows)]
        if table.title:
            lines.insert(0, _cell(table.title))
    if table.caption:
        lines.append(_cell(table.caption))
    if not console.quiet:  # past rich, which would expand the tabs
        console.file.write("\n".join(lines) + "\n")
        console.file.flush()


METHOD_LABELS = {
    "paper": "transferred (paper IRL)",
    "maxent": "transferred (max-ent IRL)",
    "random_actions": "random actions",
    "random_weights": "random weights",
    "oracle": "oracle (paper IRL on the actual demo)",
    "adaptive": "adaptive (online Bayesian update)",
    "hindsight": "hindsight (best particle for the demo)",
}


def print_results(summary: pd.DataFrame, tests: pd.DataFrame, n_steps: int, *,
                  predictions: pd.DataFrame | None = None,
                  hyperparameters: pd.DataFrame | None = None) -> None:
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
    print_table(table)
    console.print("¹ as the paper printed it: std of the per-timestep means / √steps")
    console.print("² standard error over participants")
    for row in tests.itertuples():
        p = "p < 0.001" if row.p < 0.001 else f"p = {row.p:.3f}"
        console.print(f"{row.method} vs {row.baseline.replace('_', ' ')}: "
                      f"t({row.df}) = {row.t:.2f}, {p}")
    if predictions is not None:
        print_beyond_paper(summary, predictions, hyperparameters)


def print_beyond_paper(summary: pd.DataFrame, predictions: pd.DataFrame,
                       hyperparameters: pd.DataFrame | None) -> None:
    """The gaps to `paper` per step, and where `adaptive`'s hyperparameters came from."""
    from pipeline.transfer import gap_by_step

    means = summary.set_index("method").mean_accuracy
    for method in ("oracle", "hindsight", "adaptive"):
        if method in means.index and "paper" in means.index:
            gap = gap_by_step(predictions, method, "paper")
            console.print(f"{method} − paper: {means[method] - means['paper']:+.3f}; by step: "
                          + " ".join(f"{g:+.2f}" for g in gap.gap))
    if hyperparameters is not None and len(hyperparameters):
        chosen = hyperparameters.groupby(["source", "temperature", "prior_width"]).size()
        console.print("adaptive hyperparameters: " + "; ".join(
            f"temperature {t:g}, prior width {w:g} "
            + (f"in {n} of {len(hyperparameters)} leave-one-participant-out folds" if source == "lopo"
               else "from study.toml (not cross-validated)")
            for (source, t, w), n in chosen.items()))


def print_truth(comparisons: list[TruthComparison]) -> None:
    console.print("How close the learned weights are to the true ones "
                  "(cosine similarity; weights matter only up to scale), beside the untrained "
                  "all-ones vector the fits start from:", soft_wrap=True)
    for c in comparisons:
        console.print(f"  {c.method}: mean {c.mean:.3f}, min {c.min:.3f} over {c.n} participants "
                      f"(all-ones: mean {c.ones_mean:.3f})", soft_wrap=True)


def progress_bars(progress: Progress) -> ProgressFactory:
    """One rich task per recording, updated from the stage's progress callback."""
    def factory(label: str) -> Callable[[int, int | None], None]:
        task = progress.add_task(label, total=None)

        def update(done: int, total: int | None) -> None:
            progress.update(task, completed=done, total=total)
        return update
    return factory


class FramesPerSecond(ProgressColumn):
    def render(self, task: Task) -> Text:
        return Text(f"{task.speed:.0f} frames/s" if task.speed else "")


def new_progress() -> Progress:
    """Per recording: frames done of total, frames/s, ETA."""
    return Progress(TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(),
                    FramesPerSecond(), TimeRemainingColumn(), console=console, transient=True,
                    disable=not console.is_terminal)  # a pipe gets no bars (nor their blank line)


@contextlib.contextmanager
def render_bars() -> Iterator[ProgressFactory]:
    """Progress bars for what a command may render first (a simulated session's videos)."""
    with new_progress() as progress:
        yield progress_bars(progress)


def print_outcomes(session: Session, outcomes: list[Outcome]) -> None:
    from pipeline.segment import format_quality

    for outcome in outcomes:
        mark, style = {"written": ("✓", "green"), "up to date": ("=", "green"), "no video": ("·", ""),
                       "failed": ("✗", "red"), "not run": ("·", "red")}[outcome.status]
        where = f" {outcome.output}" if outcome.output else ""
        # soft_wrap: one line per recording however narrow the terminal (or a pipe) is
        console.print(styled(style, mark, f" {outcome.stage} {session.participant} {outcome.task}: "
                             f"{outcome.status}{where}"
                             + (f" ({outcome.message})" if outcome.message else "")),
                      soft_wrap=True)
        if outcome.report is not None:
            console.print(format_quality(outcome.report), soft_wrap=True)


def print_run(study: Study, run: SessionRun) -> None:
    from pipeline.transfer import FEATURE_NAMES

    session = run.session
    for note in run.notes:
        console.print(note)
    if run.stopped:
        console.print(Text(f"stopped: {run.stopped}", style="red"), soft_wrap=True)
        return
    for warning in run.review_warnings:
        print_note(warning)
    console.rule(f"{session.participant}: summary")
    for task, (n_steps, flagged) in run.steps.items():
        console.print(f"{task}: {n_steps} steps found, {len(flagged)} flagged"
                      + (f" (steps {', '.join(map(str, flagged))})" if flagged else ""))
    if run.tables is not None:
        weights = run.tables.weights.set_index("method")
        console.print("weights: " + "; ".join(
            f"{m} " + ", ".join(f"{f}={weights.loc[m, f]:.2f}" for f in FEATURE_NAMES)
            for m in weights.index))
        predictions = run.tables.predictions
        methods = list(dict.fromkeys(predictions.method))
        table = Table(title=f"{session.participant}: next-action prediction, actual task")
        table.add_column("step", justify="right")
        table.add_column("true action")
        for method in methods:
            table.add_column(METHOD_LABELS.get(method, method).replace("transferred ", ""))
        by = {m: predictions[predictions.method == m].set_index("step") for m in methods}
        for step in by[methods[0]].index:
            true = int(by[methods[0]].loc[step, "true_action_id"])
            table.add_row(str(step), f"{true} {study.actual.actions[true].name}",
                          *(f"{by[m].loc[step, 'accuracy']:.2f}" for m in methods))
        print_table(table)
        console.print("mean accuracy: " + ", ".join(f"{m} {by[m].accuracy.mean():.3f}" for m in by))
        if run.ones_accuracy is not None:
            console.print(f"  beside the untrained all-ones weights the fits start from: mean accuracy "
                          f"{run.ones_accuracy:.3f}", soft_wrap=True)
        adaptive = study.adaptive
        if adaptive is None:
            console.print("adaptive: not reported for a single session: its hyperparameters are chosen by "
                          "leave-one-participant-out cross-validation over a study (`study reproduce "
                          "--adaptive`, `study run --adaptive`); give [adaptive] temperature and "
                          "prior_width in the study file to report it here")
        else:
            console.print(f"adaptive: hyperparameters from {study.source or 'the study file'} "
                          f"(temperature {adaptive.temperature:g}, prior width "
                          f"{adaptive.prior_width:g}), not cross-validated")
    if run.truth:
        print_truth(run.truth)
    console.print("outputs:")
    for output in run.outputs:
        console.print(f"  {output.path}" + (f"  ({output.note})" if output.note else ""), soft_wrap=True)
        for label, line in output.hints:
            print_hint(label, line)


def print_hint(label: str, line: str) -> None:
    """A command to paste, on one line whatever the terminal width."""
    console.print(f"    {label}: $ {line}", markup=False, soft_wrap=True)


STATE_STYLES = {"done": "green", "up to date": "green", "failed": "bold red", "not run": "yellow"}


class StudyDisplay:
    """The study run's progress: tasks done of all (ETA), and per stage; failures as they come."""

    def __init__(self, progress: Progress) -> None:
        self.progress = progress
        self.bars: dict[str, TaskID] = {}

    def cluster(self, info: ClusterInfo) -> None:
        memory = f", {info.memory_limit / 2**30:.1f} GiB each" if info.memory_limit else ""
        kind = "local cluster" if info.local else "scheduler"
        self.progress.console.print(
            f"{kind} {info.scheduler}: {info.workers} worker(s), {info.threads} thread(s){memory}, "
            f"dashboard {info.dashboard or 'off'}")

    def update(self, state: StudyProgress, record: Outcome | None) -> None:
        from pipeline.jobs import RECORDING_STAGES, STAGES

        if not self.bars:
            self.bars["all"] = self.progress.add_task("study: tasks", total=state.total)
            for stage in STAGES:
                if stage in state.stages:
                    unit = "recordings" if stage in RECORDING_STAGES else "sessions"
                    label = "  study tables" if stage == "study" else f"  {stage} ({unit})"
                    self.bars[stage] = self.progress.add_task(label, total=state.stages[stage][1])
        self.progress.update(self.bars["all"], completed=state.finished)
        for stage, (done, _total) in state.stages.items():
            self.progress.update(self.bars[stage], completed=done)
        if record is not None and record.state == "failed":
            error = (record.error or "").removeprefix("error: ")
            self.progress.console.print(styled("red", "✗", f" {record.label}: failed ({error})"),
                                        soft_wrap=True)


def study_progress() -> Progress:
    return Progress(TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=True,
                    disable=not console.is_terminal)  # a pipe gets no bars (nor their blank line)


def print_bugs(report: StatusReport) -> None:
    """A task that failed of a bug of ours (not bad input) shows its traceback on stderr, as a
    bug in any other command does: `study run` goes on with the other sessions, but the bug is
    not left to a status.parquet cell."""
    import sys

    for row in report.frame.itertuples():
        if row.state == "failed" and isinstance(row.detail, str) and row.detail.startswith("Traceback"):
            who = row.participant if isinstance(row.participant, str) else row.session
            where = " ".join(str(part) for part in (row.stage, who, row.recording) if isinstance(part, str))
            print(f"bug: {where} failed (a bug of the pipeline; please report it):\n{row.detail}",
                  file=sys.stderr)


def print_status(report: StatusReport) -> None:
    """`study status`: one row per task of the last study run, then the summary line."""
    import pandas as pd

    table = Table(title=f"study run: {report.path}")
    for name, justify in (("session", "left"), ("recording", "left"), ("stage", "left"),
                          ("state", "left"), ("s", "right"), ("worker", "left")):
        table.add_column(name, justify=justify)  # type: ignore[arg-type]
    table.add_column("error / detail", overflow="fold")
    for row in report.frame.itertuples():
        who = row.participant if isinstance(row.participant, str) else row.session
        seconds = f"{row.duration_s:.1f}" if pd.notna(row.duration_s) else ""
        note = row.error if isinstance(row.error, str) else row.detail if isinstance(row.detail, str) else ""
        table.add_row(who if isinstance(who, str) else "(study)",
                      row.recording if isinstance(row.recording, str) else "", row.stage,
                      Text(row.state, style=STATE_STYLES.get(row.state, "")), seconds,
                      row.worker if isinstance(row.worker, str) else "", note)
    print_table(table)
    console.print(report.summary.line(), soft_wrap=True)
