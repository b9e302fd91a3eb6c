"""The package as a lab installs it: a wheel in a fresh venv, every command run from a folder
outside this repository (the study file, the schemas and the example come from the package)."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

from tests.helpers import ROOT


def _run(argv: list[str | Path], cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(a) for a in argv], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    """A venv in a temporary folder with the wheel built from this tree installed (nothing
    downloaded: the wheel without dependencies, which it finds in the project venv's
    site-packages through a .pth file, written after the install so pip sees none of them)."""
    tmp = tmp_path_factory.mktemp("install")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    built = _run([sys.executable, "-m", "pip", "wheel", "--no-build-isolation", "--no-deps", "-q",
                  "-w", tmp / "dist", ROOT], cwd=tmp, env=env)
    assert built.returncode == 0, built.stderr
    (wheel,) = (tmp / "dist").glob("assembly_pipeline-*.whl")
    venv = tmp / "venv"
    made = _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp, env=env)
    assert made.returncode == 0, made.stderr
    python = venv / "bin" / "python"
    done = _run([sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps",
                 "--no-index", wheel], cwd=tmp, env=env)
    assert done.returncode == 0, done.stderr
    site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     cwd=tmp, env=env).stdout.strip())
    (site / "project-venv.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return venv, env


def test_the_installed_package_is_the_wheels_not_this_tree(installed: tuple[Path, dict[str, str]],
                                                          tmp_path: Path) -> None:
    venv, env = installed
    where = _run([venv / "bin" / "python", "-c", "import pipeline as p; print(p.__file__, p.__version__)"],
                 cwd=tmp_path, env=env)
    module, package_version = where.stdout.split()
    assert Path(module).is_relative_to(venv), where
    assert package_version == tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    version = _run([venv / "bin" / "pipeline", "--version"], cwd=tmp_path, env=env)
    # outside a checkout: the version alone
    assert version.returncode == 0 and version.stdout.strip() == f"pipeline {package_version}", version
    helped = _run([venv / "bin" / "python", "-m", "pipeline", "--help"], cwd=tmp_path, env=env)
    assert helped.returncode == 0 and "pipeline init" in helped.stdout.split("examples:")[-1], helped


def test_init_simulate_run_and_reproduce_from_outside_the_repository(
        installed: tuple[Path, dict[str, str]], tmp_path: Path, study_data: Path) -> None:
    venv, env = installed
    pipeline = venv / "bin" / "pipeline"
    assert not tmp_path.is_relative_to(ROOT)

    made = _run([pipeline, "init", "lab"], cwd=tmp_path, env=env)
    assert made.returncode == 0, made.stderr
    lab = tmp_path / "lab"
    published = (ROOT / "sessions" / "study.toml").read_text()
    assert (lab / "study.toml").read_text().endswith(published)  # the published study's, to edit
    assert (lab / "study.toml").read_text().startswith("# ")      # ... with a comment saying so
    assert (lab / "sessions" / "example" / "session.toml").is_file()
    assert "pipeline run sessions/example" in (lab / "README.md").read_text()

    simulated = _run([pipeline, "simulate", "session", "--out", "sessions/P01", "--width", "320",
                      "--height", "180", "--fps", "8"], cwd=lab, env=env)
    assert simulated.returncode == 0, simulated.stderr
    ran = _run([pipeline, "run", "-v", "sessions/P01", "--out", "out"], cwd=lab, env=env)
    assert "study: study.toml (found from sessions/P01)" in ran.stdout  # the lab's own study file
    assert "Traceback" not in ran.stderr, ran.stderr
    for task in ("canonical", "actual"):
        assert f"✓ ingest P01 {task}: written out/P01/{task}.mcap" in ran.stdout, ran.stdout
        assert (lab / "out" / "P01" / f"{task}.mcap").is_file()
    # at 320x180 the corner tags are too small to find: detect says so and the run exits 1
    assert "no corner tags" in ran.stdout and ran.returncode == 1, ran.stdout
    assert (lab / "out" / "P01" / "review.rrd").is_file()

    reproduced = _run([pipeline, "-v", "study", "reproduce", "--data", study_data, "--out", "results",
                       "--workers", "1"], cwd=tmp_path, env=env)
    assert reproduced.returncode == 0, reproduced.stderr
    packaged = venv.resolve() / "lib"
    line = next(x for x in reproduced.stdout.splitlines() if x.startswith("study: "))
    assert line.endswith("(the packaged default)") and Path(line.split()[1]).is_relative_to(packaged), line
    assert (tmp_path / "results" / "summary.parquet").is_file()
