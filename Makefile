# DexMoDE: every target does its own setup (idempotent) through `make install`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: install tools proto lint test test-slow demo up clean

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

# docker-compose (Debian's package) validates the compose file offline; best effort, the test skips without it.
tools:
	@command -v docker-compose >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	  { apt-get install -y -qq docker-compose >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq docker-compose; } >/dev/null 2>&1; }; } || \
	  echo "note: docker-compose unavailable; the compose file is checked structurally only"

# pytest exits 5 when it collects nothing; that is not a failure of the suite.
test: install tools lint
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
