# Two commands do all set-up:  `make run` (install + the whole pipeline on the embedded defaults)
# and `make test` (install + the test suite). Everything lives in ./.venv.
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
export DVC_NO_ANALYTICS := 1
export DO_NOT_TRACK := true
export MLFLOW_DISABLE_TELEMETRY := true
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export AWS_EC2_METADATA_DISABLED := true

.PHONY: setup run test lint docs bench

setup: $(VENV)/.installed

# torch first and pinned: a plain `torch` would pull a multi-GB CUDA build.
$(VENV)/.installed: pyproject.toml requirements.lock
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q -U pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -r requirements.lock
	$(BIN)/pip install -q --no-deps -e '.[dev]'
	touch $@

run: setup
	$(BIN)/hil run

test: setup
	$(BIN)/pytest -q

lint: setup
	$(BIN)/ruff check hil flows tests bench
	$(BIN)/ruff format --check hil flows tests bench
	$(BIN)/mypy

# docs/cli.md is generated from the CLI (tests/test_docs.py checks it is current).
docs: setup
	$(BIN)/typer hil.cli utils docs --name hil --title "hil: the command-line reference" --output docs/cli.md

bench: setup
	for b in bench/*.py; do $(BIN)/python $$b || exit 1; done
