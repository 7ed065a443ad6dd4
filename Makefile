PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test install bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/ghost experiment median --seconds 1.5
	$(BIN)/ghost up --duration 10 --loop closed --record demo.mcap

test: $(STAMP)
	sh deploy/install-test-deps.sh
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/ghost bench core

clean:
	rm -rf $(VENV) .pytest_cache
