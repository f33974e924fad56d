# The two commands a new user needs (see README.md):
#   make run   - install everything, then run the default pipeline (dvc repro) on the built-in data
#   make test  - install everything, then run the test suite
# Installation is idempotent: a stamp file records that .venv matches pyproject.toml.

PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.croptrail-installed
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
export DVC_NO_ANALYTICS := 1

.PHONY: install run test test-fast check docs format bench clean-venv

install: $(STAMP)

$(STAMP): pyproject.toml
	@ldconfig -p | grep -q 'libusb-1.0.so.0' || { \
	  echo "installing Debian libusb-1.0-0 (needed by open3d)"; \
	  $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq libusb-1.0-0; }
	@[ -x $(BIN)/python ] || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first and pinned: otherwise pip resolves a multi-GB CUDA build (stack-notes.md)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	@touch $(STAMP)

# reports/run.json records the repro's commit, start and wall time (benchmarks/publish_results.py reads it)
run: install
	@start=$$(date +%s); started=$$(date -Iseconds); \
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/dvc repro && \
	mkdir -p reports && printf '{"commit": "%s", "command": "make run (dvc repro)", "started": "%s", "wall_time_s": %s}\n' \
	  "$$(git rev-parse HEAD 2>/dev/null || echo unknown)" "$$started" "$$(( $$(date +%s) - start ))" > reports/run.json

test: install
	$(BIN)/python -m pytest

# The edit loop: everything but the slow, drill, remote and real tests (pyproject.toml's markers), in ~2 minutes
test-fast: install
	$(BIN)/python -m pytest -m "not slow and not drill and not remote and not real"

# Lint (ruff) and types (mypy; strict on data_schema and models): CI runs this before the tests.
check: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/mkdocs build --strict --quiet

# The documentation site (mkdocs.yml) -> site/
docs: install
	$(BIN)/mkdocs build --strict

format: install
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: install
	@for b in benchmarks/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean-venv:
	rm -rf $(VENV)
