# Two commands set everything up: `make run` and `make test`.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test bench lint reproduce clean

$(BIN)/python:
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (set PYTHON=...)"; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q -e '.[test]'
	@touch $(STAMP)

# The main job on the bundled synthetic example (no ../shared needed).
run: $(STAMP)
	$(BIN)/pipeline simulate study --out out/example-study --seed 7
	$(BIN)/pipeline study reproduce --data out/example-study --out out/example --truth out/example-study/truth_weights.csv

test: $(STAMP)
	$(BIN)/ruff check pipeline tests bench
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python bench/run.py

# Reproduce the published study from ../shared/study-2022 (or $$STUDY_DATA).
reproduce: $(STAMP)
	$(BIN)/pipeline study reproduce --data $${STUDY_DATA:-../shared/study-2022} --out out/study-2022

lint: $(STAMP)
	$(BIN)/ruff check pipeline tests bench

clean:
	rm -rf out .pytest_cache
