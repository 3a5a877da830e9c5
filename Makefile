# DexMoDE: every target does its own setup (idempotent) through `make install`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: install proto proto-check lint test test-slow demo up bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# torch: the local CPU build when it is on disk, otherwise any release in our range.
	$(PY) -m pip install -q torch==2.13.0 || $(PY) -m pip install -q 'torch>=2.4,<2.15'
	$(PY) -m pip install -q -e '.[all,dev]'
	@touch $@

proto: install
	scripts/gen_proto.sh

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy services/common

# pytest exits 5 when it collects nothing; that is not a failure of the suite.
test: install lint
	@rc=0; $(PY) -m pytest $(PYTEST_ARGS) || rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest: no tests collected"; exit 0; fi; exit $$rc

test-slow: install
	$(PY) -m pytest -m slow $(PYTEST_ARGS)

demo: install
	$(VENV)/bin/dexmode demo

up: install
	$(VENV)/bin/dexmode up

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache out
