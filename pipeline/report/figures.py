"""The study's figures, drawn from its tables alone (matplotlib, Agg canvas), and written.

`study_figures(predictions, weights, summary, tests)` is pure: tables in, one
`StudyFigure` (a matplotlib `Figure`, its file stem and caption) per figure out.
`write_figures(tables, folder)` saves each as PNG and SVG (`paper` style: PDF, SVG and a
300 dpi PNG, and captions.md), atomically, and copies a figure whose tables are unchanged.

The figures: the three of the methods (`accuracy_per_step`, `weights`,
`participant_accuracy`: method_figures.py) and, where study.toml declares
`[[questionnaire.comparisons]]` and the tables have the participants' answers, `factors` and
`similarity` (answer_figures.py). What they share, the styles and one colour per method:
drawing.py. Which methods appear is decided by the tables; `labels.py` only orders, names and
groups them.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import matplotlib.backends.backend_pdf
import matplotlib.backends.backend_svg
import pandas as pd
import scipy.stats
from fontTools import subset
from matplotlib import rc_context
from matplotlib.figure import Figure

from pipeline import __version__
from pipeline.io.atomic import atomic_path
from pipeline.io.processes import process_map
from pipeline.model.study import QuestionnaireSpec
from pipeline.report.answer_figures import ANSWER_FIGURES, answers_figure, comparisons_record, has_answers
from pipeline.report.drawing import (  # noqa: F401  (re-exported: the figures' public names)
    CAPTIONS_FILE,
    DPI,
    FEATURE_TEXT,
    FORMATS,
    MIN_TEXT_PT,
    OKABE_ITO,
    PAGE_WIDTH,
    STYLE_DPI,
    STYLE_FORMATS,
    STYLE_RC,
    STYLES,
    TRUTH_COLOUR,
    WEIGHTS_SOURCE,
    WORSE_COLOUR,
    StudyFigure,
    accuracy_matrix,
    method_colours,
    participant_means,
    step_mean_and_se,
)
from pipeline.report.labels import method_label  # noqa: F401  (re-exported)
from pipeline.report.method_figures import (  # noqa: F401  (re-exported)
    accuracy_per_step_figure,
    comparisons,
    participant_accuracy_figure,
    weights_figure,
)

# Each figure from the tables (and study.toml's questionnaire, for the answers' figures); the
# costliest first, so that parallel workers finish together. Names are looked up when called
# (tests replace a figure's function).
FIGURE_BUILDERS: dict[str, Callable[..., StudyFigure]] = {
    "factors": lambda t, style="report", questionnaire=None: answers_figure(
        "factors", t, questionnaire, style=style),
    "weights": lambda t, style="report", questionnaire=None: weights_figure(
        t["weights"], truth=t.get("truth"), style=style),
    "participant_accuracy": lambda t, style="report", questionnaire=None: participant_accuracy_figure(
        t["predictions"], t.get("tests"), style=style),
    "accuracy_per_step": lambda t, style="report", questionnaire=None: accuracy_per_step_figure(
        t["predictions"], t["summary"], style=style),
    "similarity": lambda t, style="report", questionnaire=None: answers_figure(
        "similarity", t, questionnaire, style=style),
}
FIGURE_ORDER = ("accuracy_per_step", "weights", "participant_accuracy", *ANSWER_FIGURES)
# The tables each figure is drawn from: its fingerprint (a changed one is redrawn).
FIGURE_TABLES = {"weights": ("weights", "truth"), "participant_accuracy": ("predictions", "tests"),
                 "accuracy_per_step": ("predictions", "summary"),
                 **{name: ("participants", "weights", "predictions") for name in ANSWER_FIGURES}}
# Imported once here, before the figure workers fork (`study reproduce` imports this module
# while the transfer computes): otherwise every worker imports them again at its first PDF
# (fontTools' subsetter, for the embedded fonts) and first Spearman's rho, about a second each.
_PRELOADED = (matplotlib.backends.backend_pdf, matplotlib.backends.backend_svg, subset, scipy.stats)
FIGURE_KEY = "figure"  # the provenance record's entry with the fingerprint
# Bump when what a figure looks like changes (2: the paper style in STIX; 3: laid out at its
# print size, PAGE_WIDTH wide at most): figures drawn by
# another version are redrawn, not copied; the package version alone does not move between
# releases.
DRAWING_VERSION = 3
# Titles at a fixed height: matplotlib otherwise measures every axis' tick labels at each save
# to lift a title clear of top ticks, which these figures do not have (a sixth of a PDF's time).
BUILD_RC = {"axes.titley": 1.0}


def study_figures(predictions: pd.DataFrame, weights: pd.DataFrame, summary: pd.DataFrame,
                  tests: pd.DataFrame | None = None, *, truth: pd.DataFrame | None = None,
                  participants: pd.DataFrame | None = None,
                  questionnaire: QuestionnaireSpec | None = None,
                  style: str = "report") -> list[StudyFigure]:
    """The figures from the study tables, in FIGURE_ORDER; nothing is read or written. The
    answers' figures only with `participants` and a `questionnaire` declaring their comparisons.
    A figure saved by hand takes the style's typeface within `rc_context(STYLE_RC[style])`
    (its tick labels are made when it is drawn); `write_figures` saves them so."""
    _check_style(style)
    tables = {"predictions": predictions, "weights": weights, "summary": summary, "tests": tests,
              "truth": truth, "participants": participants}
    with rc_context(BUILD_RC | STYLE_RC[style]):
        return [FIGURE_BUILDERS[name](tables, style=style, questionnaire=questionnaire)
                for name in drawable(tables, questionnaire)]


def drawable(tables: Mapping[str, pd.DataFrame | None],
             questionnaire: QuestionnaireSpec | None) -> list[str]:
    """The figures these tables make, in FIGURE_ORDER."""
    return [name for name in FIGURE_ORDER
            if name not in ANSWER_FIGURES or has_answers(name, tables, questionnaire)]


def _check_style(style: str) -> None:
    if style not in STYLES:
        raise ValueError(f"unknown figure style {style!r}; expected one of {', '.join(STYLES)}")


def table_digest(frame: pd.DataFrame | None) -> str | None:
    """SHA-256 of a table's values, columns and types (not of a file: the Parquet files carry
    the time they were written)."""
    import pyarrow as pa

    if frame is None:
        return None
    table = pa.Table.from_pandas(frame, preserve_index=False)  # list columns too (predictions)
    table = table.replace_schema_metadata()  # pandas' own metadata: its index, its version
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return hashlib.sha256(sink.getvalue()).hexdigest()


def figure_fingerprint(name: str, tables: Mapping[str, pd.DataFrame | None], style: str,
                       questionnaire: QuestionnaireSpec | None = None) -> dict[str, Any]:
    """What a figure depends on: its tables' digests, the style, the package's and the drawing
    code's versions (the answers' figures: also study.toml's comparisons)."""
    found = {"name": name, "style": style, "version": __version__, "drawing": DRAWING_VERSION,
             "tables": {t: table_digest(tables.get(t)) for t in FIGURE_TABLES[name]}}
    if name in ANSWER_FIGURES:
        found["comparisons"] = comparisons_record(name, questionnaire)
    return found


def _save_figure(job: tuple[str, Mapping[str, pd.DataFrame], Path, dict[str, Any], str,
                            QuestionnaireSpec | None]) -> tuple[list[Path], str]:
    """Draw one figure and write it in every format (in a worker process, or not); the paths
    and the caption."""
    name, tables, folder, base, style, questionnaire = job
    with rc_context(BUILD_RC | STYLE_RC[style]):
        item = FIGURE_BUILDERS[name](tables, style=style, questionnaire=questionnaire)
    record = json.dumps(base | {FIGURE_KEY: figure_fingerprint(name, tables, style, questionnaire)},
                        sort_keys=True, default=str)
    written = []
    dpi = STYLE_DPI[style]
    # Text as text: TrueType (42) in PDFs, not Type 3 glyph procedures.
    with rc_context({"svg.hashsalt": "assembly-pipeline", "svg.fonttype": "none", "pdf.fonttype": 42,
                     **STYLE_RC[style]}):
        for fmt in STYLE_FORMATS[style]:
            target = folder / f"{item.name}.{fmt}"
            metadata: dict[str, str | None]
            if fmt == "pdf":  # PDF's own keys; no date, so the same tables give the same file
                metadata = {"Title": item.name, "Subject": item.caption, "Keywords": record,
                            "CreationDate": None}
            else:
                metadata = {"Title": item.name, "Description": item.caption}
            if fmt == "svg":
                metadata |= {"Date": None, "Source": record}
            elif fmt == "png":
                metadata["pipeline.provenance"] = record
            with atomic_path(target, suffix=f".{fmt}") as tmp:
                if fmt == "png" and style == "paper":
                    _save_opaque_png(item.figure, tmp, metadata)
                else:
                    item.figure.savefig(tmp, format=fmt, dpi=dpi, metadata=metadata)
            written.append(target)
    return written, item.caption


def _save_opaque_png(figure: Figure, target: Path, metadata: Mapping[str, str | None]) -> None:
    """The figure as an RGB PNG at its own dpi, zlib level 1: at 300 dpi, encoding the RGBA
    that savefig writes is most of the drawing time; the background is opaque white anyway,
    and level 1 instead of 6 costs ~10 % in size for half the time (bench/bench_figures.py)."""
    import matplotlib
    from PIL import Image
    from PIL.PngImagePlugin import PngInfo

    canvas = figure.canvas
    canvas.draw()
    info = PngInfo()
    for key, value in {"Software": f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/",
                       **metadata}.items():
        if value is not None:
            info.add_text(key, value)
    image = Image.frombuffer("RGBA", canvas.get_width_height(), canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
    image.convert("RGB").save(target, format="png", compress_level=1, pnginfo=info,
                              dpi=(figure.dpi, figure.dpi))


def _unchanged(previous: Path | None, name: str, fingerprint: dict[str, Any], style: str) -> bool:
    """Whether `previous` holds this figure, in every format, drawn from the same tables."""
    from pipeline.io.outputs import figure_provenance

    if previous is None:
        return False
    files = [previous / f"{name}.{fmt}" for fmt in STYLE_FORMATS[style]]
    if not all(f.is_file() and not f.is_symlink() for f in files):
        return False
    svg = previous / f"{name}.svg"
    if figure_provenance(svg).get(FIGURE_KEY) != fingerprint:
        return False
    return style != "paper" or _previous_caption(previous, name) is not None


def _previous_caption(previous: Path, name: str) -> str | None:
    """A figure's caption as the earlier captions.md has it (None: not there)."""
    path = previous / CAPTIONS_FILE
    if not path.is_file():
        return None
    sections = path.read_text(encoding="utf-8").split("\n## ")
    for section in sections[1:]:
        head, _, body = section.partition("\n\n")
        if head.strip() == f"`{name}`":
            return body.rstrip("\n")
    return None


def write_figures(tables: Mapping[str, pd.DataFrame | None], folder: str | Path, *,
                  provenance: Mapping[str, Any] | None = None, workers: int = 1,
                  style: str = "report", previous: str | Path | None = None,
                  questionnaire: QuestionnaireSpec | None = None) -> list[Path]:
    """Save the study figures as `folder/<name>.png` and `.svg` (`paper` style: `.pdf`, `.svg`,
    `.png` and `folder/captions.md`), one figure per worker process at a time; returns the paths
    written, in FIGURE_ORDER (captions.md last).

    `tables` needs `predictions`, `weights` and `summary` (`tests` and `truth`, the true weights,
    are used when present; `participants`, the answers, with a `questionnaire` declaring
    comparisons, for `factors` and `similarity`). Each file is renamed into place whole;
    `provenance`, with the figure's fingerprint (its tables' digests, the style, the version)
    added, goes into the PNG's text chunks (`pipeline.provenance`), the SVG's `dc:source` and
    the PDF's Keywords.
    A figure whose fingerprint is the one its file in `previous` (the figures folder being
    replaced) carries is copied from there, not drawn. SVG ids are salted with a fixed
    string and no date is written, so the same tables give the same files.
    """
    _check_style(style)
    folder = Path(folder)
    previous = Path(previous) if previous is not None else None
    base = dict(provenance) if provenance else {}
    needed = {"predictions", "weights", "summary", "tests", "truth", "participants"}
    # the answers arrive as Arrow (their fields' metadata); the figures read pandas
    shared = {name: table.to_pandas() if hasattr(table, "to_pandas") and not isinstance(table, pd.DataFrame)
              else table for name, table in tables.items() if name in needed}
    names = drawable(shared, questionnaire)
    order = [name for name in FIGURE_BUILDERS if name in names]  # the costliest first
    kept = {name for name in order if _unchanged(
        previous, name, figure_fingerprint(name, shared, style, questionnaire), style)}
    jobs = [(name, shared, folder, base, style, questionnaire) for name in order if name not in kept]
    drawn = process_map(_save_figure, jobs, workers=workers)
    written = {job[0]: paths for job, (paths, _) in zip(jobs, drawn, strict=True)}
    captions = {job[0]: caption for job, (_, caption) in zip(jobs, drawn, strict=True)}
    for name in kept:
        assert previous is not None
        paths = []
        for fmt in STYLE_FORMATS[style]:
            target = folder / f"{name}.{fmt}"
            with atomic_path(target, suffix=f".{fmt}") as tmp:
                shutil.copyfile(previous / target.name, tmp)
            paths.append(target)
        written[name] = paths
        if style == "paper":
            captions[name] = _previous_caption(previous, name) or ""
    out = [path for name in names for path in written[name]]
    if style == "paper":
        target = folder / CAPTIONS_FILE
        text = "# Figure captions\n" + "".join(f"\n## `{name}`\n\n{captions[name]}\n"
                                               for name in names)
        with atomic_path(target, suffix=".md") as tmp:
            Path(tmp).write_text(text, encoding="utf-8")
        out.append(target)
    return out
