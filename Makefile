# Two commands set everything up: `make run` and `make test`.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test bench faults accuracy lint reproduce example-study notebooks clean system-deps data-dictionary

# Rerun's SDK and CLI send anonymous usage data unless CI is set: the jobs that
# write or read .rrd files run with CI=1. (`make test` sets it inside the suite,
# after noting whether this is a real CI run.)
NO_TELEMETRY := CI=1

$(BIN)/python:
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (set PYTHON=...)"; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q -e '.[test]'
	@touch $(STAMP)

# The main job on the bundled example session (rendered on first use; no ../shared needed):
# render -> ingest -> detect -> segment -> join -> transfer -> review.
run: $(STAMP)
	$(NO_TELEMETRY) $(BIN)/pipeline run sessions/example --out out

# A synthetic study in the published layout, reproduced, with the true weights to compare.
example-study: $(STAMP)
	$(BIN)/pipeline simulate study --out out/example-study --seed 7 --population published
	$(BIN)/pipeline study reproduce --data out/example-study --out out/example-study-results --truth out/example-study/truth_weights.csv

# The analyst notebooks, executed on what `make run` / `make example-study` wrote, or on any
# output folder: STUDY_OUT=DIR for study_results (e.g. out/study-2022 of `make reproduce`), RUN_OUT=DIR
# for segmentation_quality; OUT=DIR sets both (a `study run` folder has both). Executed copies
# with their outputs go to out/notebooks/ (the committed ones stay clean); the parameters are
# injected after each notebook's `parameters` cell, as papermill does.
STUDY_OUT ?= $(or $(OUT),out/example-study-results)
RUN_OUT ?= $(or $(OUT),out)
notebooks: $(STAMP)
	$(BIN)/python notebooks/execute.py notebooks/study_results.ipynb out/notebooks/study_results.ipynb OUT=$(abspath $(STUDY_OUT))
	$(BIN)/python notebooks/execute.py notebooks/segmentation_quality.ipynb out/notebooks/segmentation_quality.ipynb OUT=$(abspath $(RUN_OUT))

# Segmentation accuracy on simulated sessions of all 19 published participants, all three profiles
# (default, hard, real: about an hour on 2 cores; `--profiles real --participants P04` for one).
accuracy: $(STAMP)
	$(NO_TELEMETRY) $(BIN)/python -m pipeline.accuracy --data $${STUDY_DATA:-../shared/study-2022}

test: $(STAMP)
	$(BIN)/ruff check pipeline tests bench
	$(BIN)/python -m pytest -q -n 2 --dist loadfile  # two workers, a test file each: the suite fits 2 cores

# System packages some tests need (Debian's chromium for the review's browser test); without
# them those tests skip, except under CI, where .ci/run installs them first.
system-deps:
	.ci/install-system-deps

bench: $(STAMP)
	$(NO_TELEMETRY) $(BIN)/python bench/run.py

# Kill and resume: `kill -9` of `pipeline run` and `study run` at every point of the matrix in
# tests/test_kill_resume.py, then the same command again (`make test` tries a few of them);
# signals under load (tests/test_signals.py): Ctrl-C to detect 50 times, study run's three.
faults: $(STAMP)
	PIPELINE_FAULTS=all $(BIN)/python -m pytest -q -rx tests/test_kill_resume.py tests/test_signals.py

# Reproduce the published study from ../shared/study-2022 (or $$STUDY_DATA).
reproduce: $(STAMP)
	$(BIN)/pipeline study reproduce --data $${STUDY_DATA:-../shared/study-2022} --out out/study-2022

# docs/data.md, the data dictionary, from schemas/ (tests/test_data_dictionary.py fails when it is stale).
data-dictionary: $(STAMP)
	$(BIN)/python -m pipeline.io.data_dictionary docs/data.md

lint: $(STAMP)
	$(BIN)/ruff check pipeline tests bench

clean:
	rm -rf out .pytest_cache .artifacts
