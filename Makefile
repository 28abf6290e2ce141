# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
# Both install .venv from requirements.lock, which pins every version; `make lock` refreshes the
# lock from pyproject.toml's ranges and `make test-latest` runs the suite on the newest versions.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements.lock
# pytest-randomly shuffles the order (the last line before the counts names its seed); repeat one
# with `make test PYTEST_ARGS="-p randomly --randomly-seed=N"`, or keep the file order with
# PYTEST_ARGS="-p no:randomly".
PYTEST_ARGS ?= -p randomly
# The lock tool, pinned like everything else, in its own venv (it is not part of the project's).
UV_VERSION := 0.13.15
TOOLS := .venv-tools
UV_STAMP := $(TOOLS)/.uv-$(UV_VERSION)
LATEST := .venv-latest

.PHONY: demo test test-latest bench lock clean

# `make .venv` only sets up: a new .venv with exactly the lock (runtime and test extras), then the
# project itself, editable, built by the lock's setuptools (no build isolation, nothing unpinned).
# Quiet unless it fails: the output goes to .venv.log, printed only on failure. The steps are
# chained with && because set -e does not act inside the left side of ||.
.venv: $(STAMP)
$(STAMP): pyproject.toml $(LOCK)
	@echo "make .venv: installing $(LOCK) into $(VENV) (log: $(VENV).log)"
	@rm -rf $(VENV)
	@( set -x && \
	   $(PY) -m venv $(VENV) && \
	   $(BIN)/python -m pip install --require-hashes -r $(LOCK) && \
	   $(BIN)/python -m pip install --no-deps --no-build-isolation -e . && \
	   $(BIN)/python -m pip check \
	 ) > $(VENV).log 2>&1 || { cat $(VENV).log; rm -rf $(VENV); \
	                           echo "make .venv failed (log: $(VENV).log)"; exit 1; }
	@touch $(STAMP)

demo: .venv
	$(BIN)/machdr-cloud demo

test: .venv
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

bench: .venv
	$(BIN)/python -m bench

# Newest versions pyproject.toml allows, for every platform and Python >= 3.11, with hashes.
lock: $(UV_STAMP)
	$(PY) -c 'import tomllib; print(*tomllib.load(open("pyproject.toml", "rb"))["build-system"]["requires"], sep="\n")' \
	  | $(TOOLS)/bin/uv pip compile --quiet pyproject.toml - --extra test --upgrade \
	      --universal --fork-strategy fewest --python-version 3.11 --generate-hashes \
	      --custom-compile-command "make lock" -o $(LOCK).new
	@if cmp -s $(LOCK).new $(LOCK); then rm $(LOCK).new; echo "$(LOCK) is up to date"; \
	 else mv $(LOCK).new $(LOCK); echo "wrote $(LOCK): make test installs it; commit it"; fi

$(UV_STAMP):
	@echo "make lock: installing uv $(UV_VERSION) into $(TOOLS)"
	@rm -rf $(TOOLS)
	@( set -x && $(PY) -m venv $(TOOLS) && $(TOOLS)/bin/python -m pip install uv==$(UV_VERSION) ) \
	  > $(TOOLS).log 2>&1 || { cat $(TOOLS).log; rm -rf $(TOOLS); exit 1; }
	@touch $@

# The suite on the newest versions (a separate .venv-latest, made anew), so drift shows on purpose.
test-latest:
	@echo "make test-latest: installing the newest versions into $(LATEST) (log: $(LATEST).log)"
	@rm -rf $(LATEST)
	@( set -x && \
	   $(PY) -m venv $(LATEST) && \
	   $(LATEST)/bin/python -m pip install --upgrade pip setuptools && \
	   $(LATEST)/bin/python -m pip install --upgrade -e '.[test]' \
	 ) > $(LATEST).log 2>&1 || { cat $(LATEST).log; echo "make test-latest: install failed"; exit 1; }
	@echo "differences from $(LOCK):"
	@$(LATEST)/bin/python tests/lockfile.py $(LOCK) | sed 's/^/  /'
	$(LATEST)/bin/python -m pytest -q $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) $(LATEST) $(TOOLS) $(VENV).log $(LATEST).log $(TOOLS).log build *.egg-info
