PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: demo test install bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# the package and its run-time dependencies only: what `make demo` needs
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e .
	touch $(STAMP)

# plus the test-only dependencies (pytest, selenium, and pyZELDA and HCIPy for the optics cross-checks)
$(TEST_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(TEST_STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/ghost experiment median --seconds 1.5
	$(BIN)/ghost up --duration 10 --loop closed --record demo.mcap

test: $(TEST_STAMP)
	sh deploy/install-test-deps.sh
	@# the tests that may run two at a time (tests/conftest.py PARALLEL) on both cores, then the rest one at a
	@# time; both passes always run and share one fresh cache of generated data, removed at the end
	@status=0; cache=$$(mktemp -d) || exit 1; export GHOST_TEST_CACHE_DIR=$$cache; \
	$(BIN)/python -m pytest -q -m parallel -n 2 --dist worksteal --durations=10 || status=1; \
	$(BIN)/python -m pytest -q -m "not parallel" --durations=15 || status=1; \
	rm -rf $$cache; exit $$status

bench: $(STAMP)
	$(BIN)/ghost bench core

clean:
	rm -rf $(VENV) .pytest_cache
