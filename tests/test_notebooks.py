"""The analyst notebooks: committed clean, one parameter, executed in a fresh kernel (nbclient)."""

from __future__ import annotations

import ast
import importlib.util
import os
import re
import subprocess
import time
from pathlib import Path

import nbformat
import pandas as pd
import pytest

from pipeline.accuracy import score_recording
from pipeline.model.errors import InputError
from pipeline.report import sessions
from pipeline.report.answer_figures import correlations
from pipeline.transfer import BASELINES, REFERENCES
from tests.procs import descendants

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
# Every notebook, the command whose output folder is its default, and the fixtures it runs on.
RUNS = {
    "study_results.ipynb": ("example-study", ["synthetic_results", "published_results"]),
    "segmentation_quality.ipynb": ("run", ["session_run"]),
}


def parameter_cell(nb: nbformat.NotebookNode) -> nbformat.NotebookNode:
    cells = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(cells) == 1
    return cells[0]


def make_target_out(target: str) -> str:
    """The folder a Makefile target writes with its last `--out`."""
    makefile = (ROOT / "Makefile").read_text()
    body = re.search(rf"^{re.escape(target)}:.*?\n((?:\t.*\n)+)", makefile, re.M)
    assert body, target
    return re.findall(r"--out (\S+)", body.group(1))[-1]


def test_every_notebook_is_executed_by_the_suite():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == sorted(RUNS)


@pytest.mark.parametrize("name", sorted(RUNS))
def test_committed_notebook_is_clean_with_one_parameter(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    for cell in code:
        assert cell.outputs == [] and cell.execution_count is None, "strip outputs before committing"
    cell = parameter_cell(nb)
    assert cell is code[0]  # at the top
    (statement,) = ast.parse(cell.source).body
    assert isinstance(statement, ast.Assign) and statement.targets[0].id == "OUT"
    target, _ = RUNS[name]
    assert ast.literal_eval(statement.value) == make_target_out(target)


def executor():
    """notebooks/execute.py, what `make notebooks` runs (a script beside the notebooks)."""
    spec = importlib.util.spec_from_file_location("notebook_execute", NOTEBOOKS / "execute.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def kernels() -> list[int]:
    """This test process's kernels still running (ipykernel_launcher below it)."""
    found = []
    for pid in descendants(os.getpid()):
        try:
            if b"ipykernel_launcher" in Path(f"/proc/{pid}/cmdline").read_bytes():
                found.append(pid)
        except OSError:
            pass  # gone meanwhile
    return found


def execute(name: str, out: Path, *, written: Path | None = None) -> nbformat.NotebookNode:
    """Run the notebook as Jupyter would (cwd notebooks/), in a fresh kernel, with OUT injected
    after its parameters cell as papermill does; the kernel is gone afterwards. With `written`,
    through the command `make notebooks` runs, which writes the executed copy there."""
    from jupyter_client.manager import KernelManager

    assert KernelManager(kernel_name="python3").ip == "127.0.0.1"  # the kernel's sockets: loopback
    if written is None:
        nb = executor().execute(NOTEBOOKS / name, {"OUT": str(out)}, cwd=NOTEBOOKS, timeout=300)
    else:
        assert executor().main([str(NOTEBOOKS / name), str(written), f"OUT={out}"]) == 0
        nb = nbformat.read(written, as_version=4)
    injected = [c for c in nb.cells if "injected-parameters" in c.metadata.get("tags", [])]
    assert [c.source for c in injected] == [f"# Parameters\nOUT = {str(out)!r}\n"]
    deadline = time.monotonic() + 10  # shut down, not abandoned: wait for the process to go
    while kernels() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert kernels() == [], "a kernel outlived its notebook"
    return nb


def printed(nb: nbformat.NotebookNode) -> str:
    """What the notebook shows as text: printed lines, and each displayed DataFrame's text form."""
    parts = []
    for cell in nb.cells:
        for o in cell.get("outputs", []) if cell.cell_type == "code" else []:
            if o.output_type == "stream" and o.name == "stdout":
                parts.append(o.text)
            elif o.output_type in ("display_data", "execute_result") and "text/plain" in o.data:
                parts.append(o.data["text/plain"] + "\n")
    return "".join(parts)


def html_tables(nb: nbformat.NotebookNode) -> int:
    """DataFrames shown as Jupyter shows them: HTML tables."""
    return sum("<table" in o.get("data", {}).get("text/html", "") for c in nb.cells
               if c.cell_type == "code" for o in c.outputs)


def images(nb: nbformat.NotebookNode) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code"
               for o in c.outputs)


def participant_means(tables: dict[str, pd.DataFrame]) -> pd.DataFrame:
    return tables["predictions"].groupby(["participant", "method"]).accuracy.mean().unstack()


def transferred_methods(tables: dict[str, pd.DataFrame]) -> list[str]:
    """What the tables predicted from the canonical demonstration: neither a baseline nor a
    reference fitted on the actual demonstration itself."""
    methods = [m for m in participant_means(tables).columns if m not in (*BASELINES, *REFERENCES)]
    assert "paper" in methods and "oracle" not in methods
    return methods


def failing_participants(tables: dict[str, pd.DataFrame]) -> list[str]:
    means = participant_means(tables)
    worse = means[transferred_methods(tables)].lt(means["random_weights"], axis=0).any(axis=1)
    return sorted(means.index[worse])


def check_study_results(nb: nbformat.NotebookNode, tables: dict[str, pd.DataFrame]) -> str:
    text = printed(nb)
    for row in tables["summary"].itertuples():
        line = next(line for line in text.splitlines() if f" {row.method} " in f" {line} "
                    and str(row.n_participants) in line)
        assert f"{row.mean_accuracy:.3f}" in line and f"{row.se_timesteps:.3f}" in line
        assert pd.isna(row.oracle_gap) or f"{row.oracle_gap:.3f}" in line.replace("-0.000", "0.000")
    for row in tables["tests"].itertuples():
        assert f"t({row.df}) = {row.t:.2f}" in text
    assert images(nb) == 5  # per step, weights, pairs; factors and similarity
    assert html_tables(nb) >= 8
    check_participants(text, tables)
    check_spearman(nb, tables)
    failing = failing_participants(tables)
    listed = re.findall(r"^(P\d+): paper", text, re.M)
    assert listed == failing
    means = participant_means(tables)
    only_oracle = set(means.index[means.oracle < means.random_weights]) - set(failing)
    assert not only_oracle & set(listed)  # the oracle ceiling falling short is not transfer failing
    assert (f"{len(failing)} of {participant_means(tables).shape[0]} participants:" if failing
            else "Transfer never did worse than random weights here.") in text
    explanations = tables["explanations"]
    for participant in failing:
        for answer in explanations[explanations.participant == participant].answer:
            assert answer in text  # their own words beside their scores
    check_oracle_gap(text, tables)
    return text


def check_participants(text: str, tables: dict[str, pd.DataFrame]) -> None:
    """The paper's demographics line, from the participants table by hand."""
    people = tables["participants"]
    gender = people.gender.astype(str).value_counts()
    line = next(line for line in text.splitlines() if line.startswith(f"{len(people)} participants ("))
    for choice, count in gender.items():
        assert f"{count} {choice.lower()}" in line
    experience = people.assembly_experience
    assert f"median {experience.median():g}, range {experience.min()}-{experience.max()}" in line


def check_spearman(nb: nbformat.NotebookNode, tables: dict[str, pd.DataFrame]) -> None:
    """The notebook's Spearman table is the figures' statistics (pipeline.report.answer_figures)."""
    from pipeline.model.study import load_study

    shown = next(o.data["text/plain"] for c in nb.cells if c.cell_type == "code" for o in c.outputs
                 if "figure" in o.get("data", {}).get("text/plain", "")[:40]
                 and "answer" in o.data["text/plain"][:200])
    study = load_study(ROOT / "sessions" / "study.toml")
    for name in ("factors", "similarity"):
        for c in correlations(name, tables, study.questionnaire):
            rho, p = ("NaN" if pd.isna(v) else f"{v:.3f}" for v in (c.rho, c.p))
            assert re.search(rf"{name}\s+{c.answer}\s+{c.measure}\s+{c.method}\s+{re.escape(rho)}"
                             rf"\s+{re.escape(p)}\s+{c.n}\s*$", shown, re.M), (name, c)


def test_notebooks_import_only_connect():
    """Only `pipeline query`'s connect() of the pipeline: no private imports in a notebook."""
    for path in sorted(NOTEBOOKS.glob("*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        for cell in nb.cells:
            if cell.cell_type != "code":
                continue
            for node in ast.walk(ast.parse(cell.source)):
                if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("pipeline"):
                    assert node.module == "pipeline.report.query", (path.name, node.module)
                    assert [a.name for a in node.names] == ["connect"], path.name
                elif isinstance(node, ast.Import):
                    assert not any(a.name.startswith("pipeline") for a in node.names), path.name
                assert not (isinstance(node, ast.Attribute) and node.attr == "to_string"), \
                    f"{path.name}: tables are shown as DataFrames, not printed"


def signed(value: float) -> str:
    return f"{round(value, 3) + 0.0:+.3f}"


def check_oracle_gap(text: str, tables: dict[str, pd.DataFrame]) -> None:
    """Per participant, oracle minus each transferred method; their means are the summary's gap."""
    means = participant_means(tables)
    section = text.split("oracle − method, mean accuracy per participant:\n", 1)[1]
    header = section.splitlines()[0].split()
    assert header[0] == "method"
    columns = header[1:]  # in the notebook's display order
    assert sorted(columns) == sorted(transferred_methods(tables))
    for participant, row in means.iterrows():
        cells = [signed(row["oracle"] - row[m]) for m in columns]
        assert re.search(rf"^{participant}\s+" + r"\s+".join(map(re.escape, cells)) + r"\s*$",
                         section, re.M), participant
    gaps = tables["summary"].set_index("method").oracle_gap
    assert "mean: " + ", ".join(f"{m} {signed(gaps[m])}" for m in columns) in section


def test_study_results_on_the_synthetic_study(synthetic_results, tmp_path):
    nb = execute("study_results.ipynb", synthetic_results.out, written=tmp_path / "executed.ipynb")
    check_study_results(nb, synthetic_results.tables())


def test_make_notebooks_takes_any_output_folder():
    """`make notebooks STUDY_OUT=DIR` (study_results), `RUN_OUT=DIR` (segmentation_quality),
    `OUT=DIR` for both; the defaults are the folders the Makefile's targets write."""
    def commands(*variables: str) -> dict[str, str]:
        dry = subprocess.run(["make", "-n", "notebooks", *variables], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout
        found = re.findall(r"notebooks/execute\.py notebooks/(\S+) out/notebooks/\1 OUT=(\S+)$", dry, re.M)
        assert sorted(name for name, _ in found) == sorted(RUNS)
        return dict(found)

    defaults = commands()
    for name, (target, _) in RUNS.items():
        assert defaults[name] == str(ROOT / make_target_out(target))
    assert commands("STUDY_OUT=/data/study-2022") == {
        "study_results.ipynb": "/data/study-2022", "segmentation_quality.ipynb": str(ROOT / "out")}
    assert set(commands("OUT=/data/run").values()) == {"/data/run"}
    assert commands("RUN_OUT=/data/run")["segmentation_quality.ipynb"] == "/data/run"


def test_study_results_on_the_published_study(published_results):
    nb = execute("study_results.ipynb", published_results.out)
    text = check_study_results(nb, published_results.tables())
    assert "t(18) = 14.22, p < 0.001" in text and " 0.870 " in text
    # docs/published-study.md's participants: transfer worse than random weights for P06, P17, P19 (paper)
    # and P08, P17, P19 (maxent); the oracle's own shortfalls (P04, P11, P20) are not listed
    tables = published_results.tables()
    assert failing_participants(tables) == ["P06", "P08", "P17", "P19"]
    means = participant_means(tables)
    assert set(means.index[means.oracle < means.random_weights]) - set(failing_participants(tables))


def test_segmentation_quality_on_a_rendered_session(session_run):
    nb = execute("segmentation_quality.ipynb", session_run.out)
    text = printed(nb)
    folder = session_run.out / session_run.participant
    truth = pd.read_csv(session_run.session / "truth.csv")
    for task in ("canonical", "actual"):
        actions = pd.read_parquet(folder / f"{task}.actions.parquet")
        flagged = int(actions["flags"].map(len).gt(0).sum())
        assert re.search(rf"P03 +{task} +{len(actions)} +{flagged} +{int(actions.corrected.sum())} ",
                         text), task
        score = score_recording(actions, truth[truth.task == task], "P03", task=task, profile="")
        assert re.search(rf"P03 +{task} +{score.steps} +{score.exact} +{score.edit_distance} ", text)
        assert f"P03 {task}: true sequence {truth[truth.task == task].action_id.tolist()}" in text \
            or score.exact
    assert images(nb) == 4  # confidence, durations, visibility of each task
    visibility = sessions.tag_visibility(session_run.out)
    best = visibility.sort_values("visible_fraction").iloc[-1]
    assert re.search(rf"{re.escape(best.object)} +{best.visible_fraction:.2f}", text)


def test_output_folder_parameter_is_found_from_notebooks(tmp_path, monkeypatch):
    project = tmp_path / "project"
    (project / "notebooks").mkdir(parents=True)
    (project / "pyproject.toml").write_text("")
    monkeypatch.chdir(project / "notebooks")
    with pytest.raises(InputError, match="output folder not found: run `make run` first"):
        sessions.resolve_output_folder("out", made_by="make run")
    (project / "out").mkdir()
    assert sessions.resolve_output_folder("out", made_by="make run") == project / "out"
    assert sessions.resolve_output_folder(project / "out", made_by="x") == project / "out"


def test_session_summaries_without_video_are_empty(synthetic_results):
    """A study folder has no recordings: the notebook's tables come out empty, not wrong."""
    assert sessions.quality_reports(synthetic_results.out).empty
    assert sessions.tag_visibility(synthetic_results.out).empty
    assert sessions.truth_errors(synthetic_results.out).empty


def test_truth_is_found_through_provenance(session_run, tmp_path):
    folder = session_run.out / session_run.participant
    assert sessions.simulator_truth(folder) == session_run.session / "truth.csv"
    errors = sessions.truth_errors(session_run.out)
    assert sorted(errors.task) == ["actual", "canonical"]
    visibility = sessions.tag_visibility(session_run.out)
    assert set(visibility.task) == {"canonical", "actual"} and visibility.visible_fraction.between(0, 1).all()


def test_truth_behind_a_relative_session_path(tmp_path, monkeypatch, synthetic_results):
    """`make run` records `sessions/example/session.toml` relative to the project folder;
    the notebook runs elsewhere (notebooks/) and still finds the truth beside it."""
    from pipeline.io.provenance import provenance
    from pipeline.io.tables import write_table

    project = tmp_path / "project"
    (project / "sessions" / "P01").mkdir(parents=True)
    (project / "sessions" / "P01" / "session.toml").write_text('participant = "P01"\n')
    (project / "sessions" / "P01" / "truth.csv").write_text("task,step,action_id,t_start,t_end\n")
    weights = synthetic_results.tables()["weights"]
    monkeypatch.chdir(project)
    record = provenance({"session": Path("sessions/P01/session.toml")}, {}, "transfer")
    write_table(weights[weights.participant == "P01"], "weights",
                project / "out" / "P01" / "weights.parquet", provenance=record)
    (project / "notebooks").mkdir()
    monkeypatch.chdir(project / "notebooks")
    found = sessions.simulator_truth(project / "out" / "P01")
    assert found is not None and found.resolve() == project / "sessions" / "P01" / "truth.csv"
