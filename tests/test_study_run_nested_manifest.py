"""`study run` over a session whose manifest nests too deeply.

tomllib parses nested arrays by recursion and the schema check walks dotted-key tables by
recursion: either raised RecursionError, which no stage handles, and the whole study stopped
with a traceback. A manifest error fails its session only: the other sessions run and the
study tables are written over them; the bad session's line names its manifest.
"""

from __future__ import annotations

import pandas as pd

from tests.builders import annotated_sessions, run

NESTED = {
    "P02": "deep." + ".".join(["a"] * 5000) + " = 1\n",   # parses; validating it recursed
    "P03": "deep = " + "[" * 2000 + "]" * 2000 + "\n",    # tomllib itself recursed
}


def test_a_nested_manifest_fails_its_session_not_the_study(study, tmp_path):
    annotated_sessions(study, tmp_path, 4, seed=2)
    sessions = tmp_path / "sessions"
    for participant, nesting in NESTED.items():
        manifest = sessions / participant / "session.toml"
        manifest.write_text(nesting + manifest.read_text())
    out = tmp_path / "out"

    code, lines, err = run("study", "run", str(sessions), "--out", str(out), "--trials", "2")

    printed = "\n".join(lines) + err
    assert "Traceback" not in printed and "RecursionError" not in printed
    assert code == 1 and err == "", printed
    for participant, where in (("P02", "deep" + ".a" * 32 + ": nested more than 32 levels deep"),
                               ("P03", "arrays or inline tables nested too deeply to read")):
        manifest = sessions / participant / "session.toml"
        assert any(f"error: {manifest}: {where}" in text for text in lines), printed
    assert any("study tables over 2 of 4 sessions" in text for text in lines), printed
    weights = pd.read_parquet(out / "study" / "weights.parquet")
    assert sorted(set(weights.participant)) == ["P01", "P04"]
    assert not (out / "P02").exists() and not (out / "P03").exists()
