"""`pipeline review`: write a session's (or the study's) review recording, or serve the one
already written (`--serve` never writes). The recordings are the review stage's
(`pipeline.review`); this module finds what they are made from and where they go.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path

from pipeline.io import hints
from pipeline.io.outputs import check_output_tree
from pipeline.jobs.catalog import review_path, review_sources
from pipeline.jobs.make import ProgressFactory
from pipeline.jobs.run import prepare_session, review_study_tables, study_review_files, study_toml_args
from pipeline.jobs.session import review_session
from pipeline.model.errors import InputError
from pipeline.model.session import Session, load_session
from pipeline.model.study import load_study
from pipeline.review import ServedViewer, open_viewer, serve_review

Bars = ProgressFactory | None  # what `render_progress` opens, for a simulated session's rendering


@dataclass(frozen=True)
class Reviewed:
    """What `review_command` did: the recording written (with what it lacks), or served."""

    path: Path
    warnings: tuple[str, ...] = ()
    served: str | None = None   # serving: how it stopped
    opened: str | None = None   # --open: what starting the viewer said


def review_command(study_toml: Path | None, *, session: Path | None, study_out: Path | None,
                   out: Path, serve: bool = False, open_viewer_after: bool = False,
                   render_progress: Callable[[], AbstractContextManager[Bars]] = nullcontext,
                   on_render: Callable[[Session], None] | None = None,
                   on_note: Callable[[str], None] = lambda _note: None,
                   on_ready: Callable[[ServedViewer], None] = lambda _viewer: None) -> Reviewed:
    """`study_out`: OUT/study.rrd from the study tables in OUT; else `session`'s review.rrd under
    `out` (a simulated session's missing videos rendered first, in `render_progress`).
    With `serve`, the recording is served on 127.0.0.1 until Ctrl-C or SIGTERM and never
    written (InputError if it is missing; `on_note` hears that it is older than its inputs)."""
    if study_out is not None:
        path, sources = study_review_files(study_out)
        refresh = hints.command("pipeline", "review", "--study", study_out)
        if serve:
            return Reviewed(path, served=serve_review(path, sources, refresh=refresh, on_note=on_note,
                                                      on_ready=on_ready))
        path, warnings = review_study_tables(study_out), ()
    elif session is not None:
        study = load_study(study_toml)
        refresh = hints.command("pipeline", "review", session, "--out", out,
                                *study_toml_args(study, session))
        if serve:
            loaded = load_session(session, study, check_files=False)
            return Reviewed(review_path(out, loaded), served=serve_review(
                review_path(out, loaded), review_sources(out, loaded), refresh=refresh, on_note=on_note,
                on_ready=on_ready))
        with render_progress() as bars:
            check_output_tree(out, command="pipeline review")  # before anything is written
            prepared = prepare_session(session, study, render_progress=bars, on_render=on_render)
        result = review_session(study, prepared, out)
        assert result.output is not None
        path, warnings = result.output, result.warnings
    else:
        raise InputError(None, "review", "give a SESSION or --study OUT")
    opened = open_viewer(path, serve_command=f"{refresh} --serve") if open_viewer_after else None
    return Reviewed(path, warnings, opened=opened)
