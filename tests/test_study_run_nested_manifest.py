"""`study run` over a session whose manifest nests too deeply (issue 17, one line).

tomllib parses nested arrays by recursion and the schema check walks dotted-key tables by
recursion: either raised RecursionError, which no stage handles, and the whole study stopped
with a traceback. A manifest error fails its session only: the other sessions run and the
study tables are written over them; the bad session's line names its manifest.
"""

from __future__ import annotations

import pandas as pd

from pipeline.simulate.study import simulate_study
from tests.builders import run

NESTED = {
    "P02": "deep." + ".".join(["a"] * 5000) + " = 1\n",   # parses; validating it recursed
    "P03": "deep = " + "[" * 2000 + "]" * 2000 + "\n",    # tomllib itself recursed
}


def test_a_nested_manifest_fails_its_session_not_the_study(study, tmp_path):
    people = simulate_study(study, tmp_path / "data", 4, seed=2)
    sessions = tmp_path / "sessions"
    for person in people:
        folder = sessions / person.participant
        folder.mkdir(parents=True)
        for task in ("canonical", "actual"):
            rows = "".join(f"{k + 1},{study.tasks[task].actions[a].name}\n"
                           for k, a in enumerate(person.sequences[task]))
            (folder / f"{task}.csv").write_text("step,action\n" + rows)
        (folder / "session.toml").write_text(
            NESTED.get(person.participant, "")
            + f'participant = "{person.participant}"\nquestionnaire = "../../data/survey_data.csv"\n'
            '[recordings.canonical]\ndemonstration = "canonical.csv"\n'
            '[recordings.actual]\ndemonstration = "actual.csv"\n')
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
