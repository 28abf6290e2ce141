# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean

# `make .venv` only sets up: creates the environment and installs the project with test extras.
.venv: $(STAMP)
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: .venv
	$(BIN)/machdr-cloud demo

test: .venv
	$(BIN)/python -m pytest -q

bench: .venv
	$(BIN)/python -m bench

clean:
	rm -rf $(VENV) build *.egg-info
