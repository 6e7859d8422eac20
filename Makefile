# The two set-up commands of the README: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# Two sets, each a lock with hashes (requirements/*.txt, compiled from pyproject.toml): the service's own
# (`make demo`), and everything the suite needs on top (`make test`: training, evaluation, test tools).
RUNTIME_STAMP := $(VENV)/.installed-runtime
STAMP := $(VENV)/.installed-test

.PHONY: demo test test-fast lint venv clean serve bench lock

$(RUNTIME_STAMP): requirements/runtime.txt pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --require-hashes -r requirements/runtime.txt
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	touch $(RUNTIME_STAMP)

$(STAMP): requirements/test.txt pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --require-hashes -r requirements/test.txt
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP) $(RUNTIME_STAMP)

venv: $(STAMP)

PORT ?= 8000

demo: $(RUNTIME_STAMP)
	$(BIN)/crowdset demo --host 127.0.0.1 --port $(PORT)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	./scripts/ensure-chromium.sh
	./scripts/ensure-packages.sh nginx:nginx
	./scripts/with-redis.sh ./scripts/with-postgres.sh $(BIN)/python -m pytest -q tests

# The quick loop while changing code (4.5 min on 2 idle cores; #33 asks for 2): no browser, no slow tests, each
# test on SQLite only where it also runs on PostgreSQL (PostgreSQL's own paths still run), few property
# examples (tests/conftest.py's `fast` profile), two pytest-xdist workers. `make test` runs everything.
test-fast: $(STAMP)
	HYPOTHESIS_PROFILE=fast ./scripts/with-redis.sh ./scripts/with-postgres.sh $(BIN)/python -m pytest -q -n 2 \
		-p no:schemathesis -m "not browser and not slow and not postgres_twin" tests

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

# Relock after changing pyproject.toml's pins: each set with the hashes of its files (pip-tools, installed
# in a throw-away venv of its own).
lock:
	test -x var/piptools/bin/pip-compile || ($(PYTHON) -m venv var/piptools && var/piptools/bin/pip install -q pip-tools==7.5.1)
	var/piptools/bin/pip-compile -q --generate-hashes --strip-extras --allow-unsafe --no-emit-index-url \
		--no-emit-find-links -o requirements/runtime.txt pyproject.toml requirements/build.in
	var/piptools/bin/pip-compile -q --generate-hashes --strip-extras --allow-unsafe --no-emit-index-url \
		--no-emit-find-links --extra train -o requirements/train.txt pyproject.toml requirements/build.in
	var/piptools/bin/pip-compile -q --generate-hashes --strip-extras --allow-unsafe --no-emit-index-url \
		--no-emit-find-links --all-extras -o requirements/test.txt pyproject.toml requirements/build.in

bench: $(STAMP)
	$(BIN)/python bench/consolidate.py
	$(BIN)/python bench/serve.py

clean:
	rm -rf var test-output .pytest_cache
