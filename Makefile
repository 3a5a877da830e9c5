# DexMoDE: every target does its own setup (idempotent) through `make install`.
VENV ?= .venv
# The lock is compiled for CPython 3.11 on Linux x86_64; its hashes are that interpreter's wheels.
PYTHON ?= $(shell command -v python3.11 2>/dev/null || echo python3)
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
LOCK := requirements.lock
# Where the lock's CPU torch wheel comes from when pip's own sources do not have it.
TORCH_CPU_INDEX ?= https://download.pytorch.org/whl/cpu
LOCK_EXTRAS := --extra sim --extra vla --extra copilot --extra gateway --extra teleop --extra dataset --extra viewer --extra dev
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: install lock tools proto lint test test-slow demo up clean

install: $(STAMP)

# Every package at the lock's version and hash (torch is its CPU build), then the project itself without deps.
$(STAMP): pyproject.toml $(LOCK)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --require-hashes --no-deps -r $(LOCK) || \
	  $(PY) -m pip install -q --require-hashes --no-deps -r $(LOCK) --extra-index-url $(TORCH_CPU_INDEX)
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	$(PY) -m pip check
	@touch $@

# Re-resolve every pin from pyproject.toml's ranges (tests/roof/test_lock.py fails while they disagree): the
# development lock, then one per image (the VLA's with torch's CUDA build from the package index alone).
COMPILE = $(PY) -m piptools compile --quiet --generate-hashes --allow-unsafe --strip-extras --no-emit-index-url \
  --no-emit-find-links
lock:
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m piptools --version >/dev/null 2>&1 || $(PY) -m pip install -q pip-tools
	$(COMPILE) $(LOCK_EXTRAS) -o $(LOCK) pyproject.toml requirements/torch-cpu.in
	$(COMPILE) --extra gateway -o requirements/gateway.lock pyproject.toml
	$(COMPILE) --extra teleop -o requirements/teleop.lock pyproject.toml
	$(COMPILE) --extra copilot -o requirements/copilot.lock pyproject.toml requirements/torch-cpu.in
	PIP_CONFIG_FILE=/dev/null PIP_FIND_LINKS= $(COMPILE) --extra vla -o requirements/vla-cuda.lock \
	  pyproject.toml requirements/torch-cuda.in

proto: install
	scripts/gen_proto.sh

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy services/common services/robot_gateway services/teleop_gateway

# docker-compose and kubectl (Debian's packages) validate the compose file and render the Kubernetes manifests, and
# chromium with chromedriver runs the VR view's browser test,
# all offline; best effort, their tests skip without them.
DEBIAN_TOOLS := docker-compose kubectl chromium chromium-driver:chromedriver
tools:
	@for t in $(DEBIAN_TOOLS); do p=$${t%%:*}; c=$${t#*:}; command -v $$c >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && \
	  command -v apt-get >/dev/null 2>&1 && { apt-get install -y -qq $$p >/dev/null 2>&1 || \
	  { apt-get update -qq && apt-get install -y -qq $$p; } >/dev/null 2>&1; }; } || \
	  echo "note: $$p unavailable; its checks are skipped"; done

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
