"""`pipeline init DIR`: a new study folder a lab starts from (the published study's declaration
to edit, one example session, a README of the next commands)."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from pipeline.io.atomic import current_umask, output_error
from pipeline.model.errors import InputError
from pipeline.model.study import STUDY_FILE, default_study_path, example_session_path

EXAMPLE_SESSION = "example"

STUDY_HEADER = """\
# This study's declaration, made by `pipeline init` from the published study's
# (Nemlekar et al., RO-MAN 2022): edit the tasks, the questionnaire columns and the
# recording rig to describe your own study. Every command run in this folder, or in a
# folder below it, uses this file (`pipeline -v ...` says which study file a command uses;
# `--study FILE` chooses another). A file that does not validate is reported by key.
#
"""

README = """\
# {name}

A study folder made by `pipeline init`:

- `study.toml`: the study's declaration (tasks, questionnaire columns, rig); edit it.
- `sessions/{example}/session.toml`: an example session. Its videos and questionnaire
  are simulated and rendered on first use; a real session names its own video files.

Next commands, run from this folder:

    pipeline run sessions/{example} --out out        # every stage on the example session
    pipeline query --tables --out out                # the tables it wrote
    pipeline review sessions/{example} --out out --serve   # look at it in a browser (127.0.0.1)
    pipeline simulate session --out sessions/P02 --participant 2   # another simulated session
    pipeline study run sessions --out out            # every session, then the study tables

`pipeline COMMAND --help` lists each command's options, with their defaults and examples.
"""


def init_study_folder(folder: Path) -> list[Path]:
    """Make `folder` (new or empty) a study folder; nothing is left behind when it fails.
    Returns the files written."""
    folder = Path(folder)
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise InputError(folder, None, "exists and is not a folder (give a new or empty folder)")
    if folder.is_dir() and any(folder.iterdir()):
        raise InputError(folder, None, "not empty (init makes a new study folder: give a new or "
                         "empty folder)")
    parent = folder.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.init-", dir=parent))
    except OSError as exc:
        raise output_error(exc, folder) from None
    try:
        files = {
            STUDY_FILE: STUDY_HEADER + default_study_path().read_text(encoding="utf-8"),
            f"sessions/{EXAMPLE_SESSION}/session.toml": example_session_path().read_text(encoding="utf-8"),
            "README.md": README.format(name=folder.name, example=EXAMPLE_SESSION),
        }
        for name, text in files.items():
            (staging / name).parent.mkdir(parents=True, exist_ok=True)
            (staging / name).write_text(text, encoding="utf-8")
        os.chmod(staging, 0o777 & ~current_umask())  # mkdtemp's 0700 -> what mkdir would have made
        os.replace(staging, folder)  # onto an empty folder too: whole or not at all
    except OSError as exc:
        with contextlib.suppress(OSError):
            shutil.rmtree(staging)
        raise output_error(exc, folder) from None
    return [folder / name for name in files]

