"""The `pipeline` command line's options, defaults, help and examples, and its entry point.

Kept light on purpose: `pipeline --help`, `pipeline COMMAND --help` and `--version` import only
this module (no numpy, pandas, SciPy, rich, ...); a parsed command runs in `pipeline.cli`, which
imports what its commands need.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from pipeline.model.errors import InputError
from pipeline.model.schemas import load_json_schema

DESCRIPTION = """Study-session data pipeline: overhead videos -> MCAP -> AprilTags -> action sequences,
joined with the questionnaire, preferences transferred from the canonical to the actual task,
reviewed in Rerun."""


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every option's help ends with its default (unless it has none, or says it itself);
    descriptions and examples keep their lines."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (action.option_strings and "default" not in text
                and not any(action.default is none for none in (None, False, argparse.SUPPRESS))):
            text += " (default: %(default)s)"
        return text


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as the pipeline's: one line, `error: --trials: ...`, exit 2
    (raised as InputError, so `main` prints it like any other bad input)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        if message.startswith("argument "):  # a bad value: name the option, nothing else
            raise InputError(None, None, message.removeprefix("argument "))
        raise InputError(None, self.prog, f"{message} (see {self.prog} --help)")


def _integer(lo: int, hi: int, *, even: bool = False) -> Callable[[str], int]:
    kind = "an even integer" if even else "an integer"

    def parse(text: str) -> int:
        value = int(text) if re.fullmatch(r"-?[0-9]+", text.strip()) else None
        if value is None or not lo <= value <= hi or (even and value % 2):
            raise argparse.ArgumentTypeError(f"expected {kind} {lo}-{hi}, got '{text}'")
        return value
    return parse


def _number(lo: float, hi: float) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not lo <= value <= hi:  # nan fails too
            raise argparse.ArgumentTypeError(f"expected a number {lo:g}-{hi:g}, got '{text}'")
        return value
    return parse


def _effects(text: str) -> tuple[str, ...]:
    """`--effects lens,knock`: the names the manifest's [simulated] effects takes ('' is none)."""
    known = load_json_schema("session.schema.json")["properties"]["simulated"]["properties"][
        "effects"]["items"]["enum"]
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    unknown = [n for n in names if n not in known]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown effect '{unknown[0]}' (effects: {', '.join(known)})")
    return names


def _out_path(text: str) -> Path:
    """An output folder whose path is text: a byte that is not UTF-8 (os.fsdecode keeps it as a
    surrogate) could not be written into the tables' and recordings' provenance, and would fail
    only at the end of a run."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        shown = os.fsencode(text).decode("utf-8", "backslashreplace")
        raise argparse.ArgumentTypeError(
            f"'{shown}' is not UTF-8 (byte 0x{os.fsencode(text[exc.start])[0]:02x}): the pipeline records "
            "its output paths as UTF-8 text; choose a folder whose name is") from None
    return Path(text)


def _scheduler(address: str) -> str:
    """A Dask scheduler address the pipeline can reach (checked here, before any work)."""
    from pipeline.jobs import check_scheduler  # only when --scheduler is given

    return check_scheduler(address)


def _simulated(field: str) -> Callable[[str], Any]:
    """An option that becomes a `[simulated]` manifest field takes that field's range."""
    spec = load_json_schema("session.schema.json")["properties"]["simulated"]["properties"][field]
    if spec["type"] == "integer":
        return _integer(spec["minimum"], spec["maximum"], even=spec.get("multipleOf") == 2)
    return _number(spec["minimum"], spec["maximum"])


# The range of every numeric option, in one place (manifest fields have theirs in schemas/).
TRIALS = _integer(1, 10_000)
WORKERS = _integer(1, 64)
PARTICIPANTS = _integer(1, 1000)
SEED = _simulated("seed")
USER_ID = _simulated("user_id")
WIDTH, HEIGHT, FPS = _simulated("width"), _simulated("height"), _simulated("fps")

STUDY_HELP = ("study declaration (default: the first study.toml in {where} or a folder above it, "
              "else the published study's, shipped with the package; -v shows which)")

# One or two examples closing every command's help, keyed by the command's words.
EXAMPLES: dict[str, tuple[str, ...]] = {
    "": ("pipeline init my-study", "pipeline run sessions/example --out out"),
    "init": ("pipeline init my-study",),
    "study": ("pipeline study reproduce --data study-2022 --out results",),
    "study reproduce": ("pipeline study reproduce --data study-2022 --out results",
                        "pipeline study reproduce --data study-2022 --out results --adaptive --trials 1000"),
    "study run": ("pipeline study run sessions --out out",
                  "pipeline study run sessions --out out --scheduler tcp://127.0.0.1:8786"),
    "study status": ("pipeline study status out",),
    "study design": ("pipeline study design",
                     "pipeline study design --study study.toml --study variant.toml --participants 100"),
    "simulate": ("pipeline simulate session --out sessions/P01",),
    "simulate study": ("pipeline simulate study --out synthetic --participants 19 --seed 7",
                       "pipeline simulate study --out synthetic --video --width 640 --height 360"),
    "simulate session": ("pipeline simulate session --out sessions/P01 --participant 1",
                         "pipeline simulate session --out sessions/P02 --width 320 --height 180 --fps 8"),
    "ingest": ("pipeline ingest sessions/P01 --out out",),
    "detect": ("pipeline detect sessions/P01 --out out --workers 2",),
    "segment": ("pipeline segment sessions/P01 --out out",),
    "run": ("pipeline run sessions/P01 --out out", "pipeline run sessions/P01 --out out --force"),
    "review": ("pipeline review sessions/P01 --out out --open", "pipeline review --study out --serve"),
    "query": ("pipeline query --tables --out out",
              'pipeline query "select * from summary" --out results --csv summary.csv'),
    "calibrate": ("pipeline calibrate board.mp4 --out camera.toml",
                  "pipeline calibrate board.mp4 --out camera.toml --squares-x 7 --squares-y 5"),
    "correct": ("pipeline correct sessions/P01 --task actual --step 3 --action 5",
                "pipeline correct sessions/P01 --task actual --step 4 --delete"),
}


def _epilog(words: str) -> str:
    return "examples:\n" + "\n".join(f"  {line}" for line in EXAMPLES[words])


def _common() -> argparse.ArgumentParser:
    """-q/-v, accepted after any command word (`pipeline run -v ...`) as well as before it."""
    common = argparse.ArgumentParser(add_help=False)
    loudness = common.add_mutually_exclusive_group()
    loudness.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                          help="print errors only")
    loudness.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                          help="also say which study declaration is used")
    return common


def _command(group: argparse._SubParsersAction, name: str, words: str, text: str,
             **kwargs: Any) -> argparse.ArgumentParser:
    return group.add_parser(name, help=text, description=kwargs.pop("description", text),
                            epilog=_epilog(words), parents=[_common()], **kwargs)


def version() -> str:
    """The package version, and the commit when running from a git checkout."""
    import subprocess

    from pipeline import __version__

    root = Path(__file__).resolve().parents[1]
    if (root / ".git").exists():  # a worktree's .git is a file
        try:
            head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                                  capture_output=True, text=True, timeout=5, check=True).stdout.strip()
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5, check=True).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            head = ""
        if head:
            return f"pipeline {__version__} (git {head}{'-dirty' if dirty else ''})"
    return f"pipeline {__version__}"


class _Version(argparse.Action):
    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, *_args: Any, **_kwargs: Any) -> NoReturn:
        print(version())
        parser.exit()


def _format_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--format", choices=["auto", "tsv", "md"], default="auto",
                        help="tables: auto draws them on a terminal and prints tab-separated rows "
                        "elsewhere (never wrapped); tsv or md (Markdown) choose")


def _study_arg(parser: argparse.ArgumentParser, flag: str = "--study", *,
               where: str = "the session folder") -> None:
    parser.add_argument(flag, dest="study", type=Path, default=None, metavar="STUDY_TOML",
                        help=STUDY_HELP.format(where=where))


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pipeline", description=DESCRIPTION, epilog=_epilog(""))
    parser.add_argument("--version", action=_Version, help="print the version and exit")
    parser.add_argument("-q", "--quiet", action="store_true", help="print errors only")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="also say which study declaration is used")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    init = _command(commands, "init", "init", "a new study folder to start from: study.toml (the "
                    "published study's, commented, to edit), sessions/ with an example, a README")
    init.add_argument("folder", type=Path, help="the folder to make (new or empty)")
    init.set_defaults(func="cmd_init", study_from=None)

    study = commands.add_parser("study", help="study-level jobs", description="study-level jobs",
                                epilog=_epilog("study")).add_subparsers(
        dest="study_command", required=True, metavar="COMMAND")
    reproduce = _command(study, "reproduce", "study reproduce", "weights, predictions and statistics "
                         "from published-layout data")
    reproduce.add_argument("--data", type=Path, required=True,
                           help="folder with survey_data.csv, canonical_demos.csv, complex_demos.csv")
    reproduce.add_argument("--out", type=_out_path, required=True,
                           help="output folder (replaced whole: new, empty or made by the pipeline)")
    _transfer_args(reproduce)
    reproduce.add_argument("--truth", type=Path, help="true weights (CSV from `simulate study`) "
                           "to compare the learned ones with (and to draw in the weights figure)")
    _figures_arg(reproduce)
    _adaptive_arg(reproduce)
    reproduce.add_argument("--workers", type=WORKERS, default=None,
                           help="worker processes for the participants and the figures (default: one "
                           "per core; the same outputs whatever their number)")
    _format_arg(reproduce)
    _study_arg(reproduce, where="the --data folder")
    reproduce.set_defaults(func="cmd_study_reproduce", study_from="data")

    study_run = _command(study, "run", "study run", "every session folder as one Dask task graph "
                         "(ingest .. review per session), then the study tables")
    study_run.add_argument("sessions", type=Path, help="folder of session folders")
    _job_args(study_run, salvage=True, transfer=True, where="SESSIONS")
    study_run.add_argument("--workers", type=WORKERS, default=None,
                           help="worker processes (default: one per core; with --scheduler: wait "
                           "until this many are connected)")
    study_run.add_argument("--scheduler", metavar="tcp://HOST:PORT", type=_scheduler,
                           help="run on this Dask scheduler (`dask scheduler`, `dask worker`) instead of "
                           "a local cluster; OUT and the sessions must be on a filesystem every worker sees")
    _figures_arg(study_run)
    _adaptive_arg(study_run)
    _format_arg(study_run)
    study_run.set_defaults(func="cmd_study_run", study_from="sessions")

    study_status = _command(study, "status", "study status", "what the last `study run` into OUT did, "
                            "per session, recording and stage (exit 1 when anything failed)")
    study_status.add_argument("out", type=Path, help="the study run's output folder")
    _format_arg(study_status)
    study_status.set_defaults(func="cmd_study_status", study_from=None)

    design = _command(study, "design", "study design", "can the canonical task teach the weights? "
                      "simulated participants, recovered weights, for each --study")
    design.add_argument("--study", dest="studies", type=Path, action="append", metavar="STUDY_TOML",
                        help="study declaration; repeat to compare (default: the first study.toml in "
                        "the current folder or above, else the published study's)")
    design.add_argument("--participants", type=int, default=200, help="simulated per population")
    design.add_argument("--seed", type=SEED, default=0, help="seed of the simulated participants")
    design.add_argument("--method", choices=["paper", "maxent"], default="paper", help="IRL method")
    design.add_argument("--population", choices=["published", "optimal"], default="published",
                        help="simulated people: `published`, fitted to the published study (noisy "
                        "demonstrators, the default); `optimal`, optimal demonstrators with weights "
                        "U[0.2, 1)^6 and U[0, 1)^6")
    design.set_defaults(func="cmd_study_design", study_from=None)

    simulate = commands.add_parser("simulate", help="synthetic data", description="synthetic data",
                                   epilog=_epilog("simulate")).add_subparsers(
        dest="simulate_command", required=True, metavar="COMMAND")
    sim_study = _command(simulate, "study", "simulate study", "a synthetic study in the published layout")
    sim_study.add_argument("--out", type=_out_path, required=True, help="folder to write")
    sim_study.add_argument("--participants", type=PARTICIPANTS, default=12, help="simulated participants")
    sim_study.add_argument("--seed", type=SEED, default=0, help="seed of everything simulated")
    sim_study.add_argument("--population", choices=["published", "optimal"], default="published",
                           help="published: fitted to the 2022 study (noisy choosers, "
                           "docs/simulated-population.md); optimal: optimal demonstrators")
    sim_study.add_argument("--video", action="store_true",
                           help="also render every participant's session (videos + manifest) "
                           "under OUT/sessions/")
    sim_study.add_argument("--profile", choices=["default", "hard", "real"], default="default",
                           help="rendering profile (hard: blur, glare, occlusions; real: what real rigs "
                           "do: lens, idle hand, knock, shadow, blur)")
    sim_study.add_argument("--width", type=WIDTH, default=1280, help="video width (px), with --video")
    sim_study.add_argument("--height", type=HEIGHT, default=720, help="video height (px), with --video")
    _study_arg(sim_study, where="the current folder")
    sim_study.set_defaults(func="cmd_simulate_study", study_from=None)

    sim_session = _command(simulate, "session", "simulate session",
                           "render one participant's overhead videos")
    sim_session.add_argument("--out", type=_out_path, required=True, help="session folder to write")
    sim_session.add_argument("--participant", type=USER_ID, default=1,
                             help="questionnaire User ID of the simulated participant")
    sim_session.add_argument("--seed", type=SEED, default=0, help="seed of the rendering and the demos")
    sim_session.add_argument("--profile", choices=["default", "hard", "real"], default="default",
                             help="rendering profile (hard: blur, glare, occlusions; real: what real "
                             "rigs do: every one of --effects)")
    sim_session.add_argument("--effects", type=_effects, metavar="NAMES",
                             help="comma-separated real-rig effects to draw instead of the "
                             "profile's: lens, idle_hand, knock, shadow, blur ('' for none)")
    sim_session.add_argument("--width", type=WIDTH, default=1280, help="video width (px)")
    sim_session.add_argument("--height", type=HEIGHT, default=720, help="video height (px)")
    sim_session.add_argument("--fps", type=FPS, default=30.0, help="frames per second")
    sim_session.add_argument("--lens", choices=["wide"], help="through a wide webcam's lens (barrel "
                             "distortion); its intrinsics go into the manifest's [camera]")
    sim_session.add_argument("--force", action="store_true",
                             help="write into a folder the simulator did not make (its own files are "
                             "overwritten, others kept)")
    for task in ("canonical", "actual"):
        sim_session.add_argument(f"--{task}", metavar="IDS",
                                 help=f"{task} action ids, comma-separated (default: the "
                                 "simulated participant's optimal order)")
    _study_arg(sim_session, where="the --out folder")
    sim_session.set_defaults(func="cmd_simulate_session", study_from="out")

    for name, text, func, extra in (
            ("ingest", "overhead videos -> MCAP", "cmd_ingest", {"salvage": True}),
            ("detect", "AprilTags in every ingested video", "cmd_detect", {"workers": True}),
            ("segment", "detections -> action sequence (applies corrections.toml)", "cmd_segment", {}),
            ("run", "the whole job for one session: ingest .. review", "cmd_run",
             {"salvage": True, "workers": True, "transfer": True})):
        job = _command(commands, name, name, text)
        job.add_argument("session", type=Path, help="session folder or its session.toml")
        _job_args(job, **extra)
        if name == "run":
            _format_arg(job)
        job.set_defaults(func=func, study_from="session")

    review = _command(commands, "review", "review", "Rerun recording of a session (or of the study)")
    review.add_argument("session", type=Path, nargs="?", help="session folder or its session.toml")
    review.add_argument("--study", dest="study_out", type=Path, metavar="OUT",
                        help="write OUT/study.rrd from the study tables in OUT instead")
    _job_args(review, study_flag="--study-toml")
    viewer = review.add_mutually_exclusive_group()
    viewer.add_argument("--open", action="store_true", help="open the native viewer")
    viewer.add_argument("--serve", action="store_true", help="serve the web viewer on 127.0.0.1")
    review.set_defaults(func="cmd_review", study_from="session")

    query = _command(commands, "query", "query", "SQL (DuckDB) over an output folder's tables")
    query.add_argument("sql", nargs="?", help="one SELECT over the views (list them with --tables)")
    query.add_argument("--out", type=_out_path, default=Path("out"), help="output folder")
    query.add_argument("--tables", action="store_true", help="list the views and their columns")
    query.add_argument("--allow", type=Path, action="append", default=[], metavar="PATH",
                       help="a file or folder the SQL may read too (a CSV beside the outputs); repeatable")
    target = query.add_mutually_exclusive_group()
    target.add_argument("--csv", type=Path, metavar="FILE", help="write every row to FILE as CSV "
                        "(- for standard output)")
    target.add_argument("--parquet", type=Path, metavar="FILE", help="write every row to FILE "
                        "(- for standard output, when it is not a terminal)")
    query.add_argument("--force", action="store_true", help="replace an existing FILE that is not "
                       "an earlier export of this command")
    _format_arg(query)
    query.set_defaults(func="cmd_query", study_from=None)

    calibrate = _command(commands, "calibrate", "calibrate", "camera intrinsics from a video of a "
                         "printed ChArUco board (writes a [camera] table for session manifests)")
    calibrate.add_argument("video", type=Path, help="a short recording of the board, moved and tilted "
                           "over the whole frame")
    calibrate.add_argument("--out", type=Path, required=True, help="TOML file to write, e.g. camera.toml")
    calibrate.add_argument("--force", action="store_true", help="replace --out if it exists")
    calibrate.add_argument("--squares-x", type=_integer(3, 100), default=5, help="squares across")
    calibrate.add_argument("--squares-y", type=_integer(3, 100), default=7, help="squares down")
    calibrate.add_argument("--square-mm", type=_number(0.1, 10_000), default=40.0, help="side of a square")
    calibrate.add_argument("--marker-mm", type=_number(0.1, 10_000), default=20.0, help="side of a marker")
    calibrate.add_argument("--dictionary", default="DICT_6X6_250", help="ArUco dictionary of the markers")
    calibrate.set_defaults(func="cmd_calibrate", study_from=None)

    correct = _command(commands, "correct", "correct", "correct one step of a segmentation "
                       "(writes the session's corrections.toml)")
    correct.add_argument("session", type=Path, help="session folder or its session.toml")
    correct.add_argument("--task", required=True, help="task key (canonical, actual)")
    correct.add_argument("--step", type=int, required=True,
                         help="the step as the actions table and the review number it")
    edit = correct.add_mutually_exclusive_group()
    edit.add_argument("--insert", action="store_true",
                      help="insert --action before --step (the number of steps appends)")
    edit.add_argument("--delete", action="store_true", help="delete the step")
    correct.add_argument("--action", help="the step's action: name (as in study.toml) or id")
    correct.add_argument("--t-start", dest="t_start", type=float, help="seconds from the first frame")
    correct.add_argument("--t-end", dest="t_end", type=float, help="seconds from the first frame")
    correct.add_argument("--out", type=_out_path, default=Path("out"), help="output folder")
    _study_arg(correct)
    correct.set_defaults(func="cmd_correct", study_from="session")
    return parser


def _figures_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--figures", choices=["report", "paper"], default="report",
                        help="figure style: report (title and caption in the image, PNG + SVG) or "
                        "paper (captions in figures/captions.md, PDF + SVG + 300 dpi PNG, "
                        "colourblind-safe palette)")


def _adaptive_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--adaptive", action="store_true",
                        help="also the `adaptive` and `hindsight` methods (hyperparameters by "
                        "leave-one-participant-out cross-validation; its cost: docs/performance.md)")


def _transfer_args(job: argparse.ArgumentParser) -> None:
    job.add_argument("--trials", type=TRIALS, default=100, help="random-weight trials")
    job.add_argument("--seed", type=SEED, default=0, help="seed of the random-weight baseline")


def _job_args(job: argparse.ArgumentParser, *, study_flag: str = "--study", salvage: bool = False,
              workers: bool = False, transfer: bool = False, where: str = "the session folder") -> None:
    """The options a session job takes: only those its stages use."""
    job.add_argument("--out", type=_out_path, default=Path("out"), help="output folder")
    job.add_argument("--force", action="store_true", help="redo outputs that are up to date")
    if salvage:
        job.add_argument("--salvage", action="store_true",
                         help="keep the readable parts of a truncated or damaged video")
    if workers:
        job.add_argument("--workers", type=WORKERS, default=2,
                         help="worker processes (they split the detection)")
    if transfer:
        _transfer_args(job)
    _study_arg(job, study_flag, where=where)


def parse(argv: Sequence[str] | None = None) -> argparse.Namespace | int:
    """The parsed command line, or the exit code of a bad one (its error printed)."""
    try:
        return build_parser().parse_args(argv)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def main(argv: Sequence[str] | None = None) -> int:
    """Parse here (help and errors need nothing else), then run the command in `pipeline.cli`."""
    args = parse(argv)
    if isinstance(args, int):
        return args
    from pipeline import cli

    return cli.dispatch(args)


def run() -> NoReturn:
    """The `pipeline` command: `main()`, then exit without the interpreter's final collections.

    Everything still on the heap at exit (pandas, SciPy, matplotlib) is reachable, so those
    passes free nothing the exit would not, and cost time on every command. Frozen objects are
    still finalized by reference counting; Python never promised `__del__` at exit to the rest.
    """
    code = main()
    gc.freeze()
    sys.exit(code)
