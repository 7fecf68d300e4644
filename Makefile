# The README's two commands: `make demo` (set up + run the main job) and `make test` (set up + run the tests).
# Each does its own set-up on a fresh machine: a virtual environment in .venv, the package with its
# extras, and OSMesa for MuJoCo's CPU renderer.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= osmesa
export PYOPENGL_PLATFORM ?= osmesa

.PHONY: setup demo test clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	@if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then \
	  echo "installing libosmesa6 (MuJoCo CPU rendering)"; \
	  (apt-get update -qq && apt-get install -y -qq libosmesa6) >/dev/null; fi
	$(BIN)/python -m pip install -q -e '.[test,parity]'
	@# LeRobot's port of the Diffusion Policy UNet is the baseline's parity reference; only its source is
	@# needed (tests/policy/test_diffusion_policy.py), not its many dependencies
	$(BIN)/python -m pip install -q --no-deps lerobot==0.4.4
	@touch $@

setup: $(VENV)/.installed

demo: setup
	$(BIN)/dreamitate demo

test: setup
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
