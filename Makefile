# Two commands from a fresh clone, each setting up what it needs on first use:
#
#   make demo    the shipped PPO_CROP policy against the shipped hand-written properties (about 30 s)
#   make test    ruff and the whole test suite, as CI runs it (.ci/run calls it)
#   make fast    the fast loop while editing (training, subprocesses and reports left out)
#
# The virtual environment is .venv: the CPU build of torch goes in first, so that nothing pulls a multi-GB CUDA
# build, then the package in editable mode (demo: no extras; test: dev, bench for stable-baselines3, ray for the
# --backend ray tests, and onnxscript for torch.onnx.export's default exporter). A stamp per extras set, redone when
# pyproject.toml changes, keeps later runs from reinstalling.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH := torch==2.13.0

.PHONY: demo test fast

demo: $(VENV)/.installed-demo
	$(BIN)/crop-verify models/ppo_crop_fixed.onnx hardcoded --time-limit 5

test: $(VENV)/.installed-test
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

fast: $(VENV)/.installed-test
	$(BIN)/python -m pytest -m "not slow"

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH)

$(VENV)/.installed-demo: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e ".[dev,bench,ray]" onnxscript
	touch $@
