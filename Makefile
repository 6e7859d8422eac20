# The two set-up commands of the README: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint venv clean serve bench

$(STAMP): requirements.lock pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q -r requirements.lock
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

venv: $(STAMP)

PORT ?= 8000

demo: $(STAMP)
	$(BIN)/crowdset demo --host 127.0.0.1 --port $(PORT)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	./scripts/ensure-chromium.sh
	./scripts/with-postgres.sh $(BIN)/python -m pytest -q tests

# The quick loop while changing code (under 2 minutes on 2 idle cores): no browser, no slow tests, each
# test on SQLite only where it also runs on PostgreSQL (PostgreSQL's own paths still run), few property
# examples (tests/conftest.py's `fast` profile), two pytest-xdist workers. `make test` runs everything.
test-fast: $(STAMP)
	HYPOTHESIS_PROFILE=fast ./scripts/with-postgres.sh $(BIN)/python -m pytest -q -n 2 -p no:schemathesis \
		-m "not browser and not slow and not postgres_twin" tests

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python bench/consolidate.py
	$(BIN)/python bench/serve.py

clean:
	rm -rf var test-output .pytest_cache
