# One-command set-up: `make demo` and `make test` install everything on a fresh machine first.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint clean-venv

setup: $(STAMP) .vulkan/lvp_icd.json

.vulkan/lvp_icd.json: tools/fetch_vulkan.sh
	bash tools/setup_system.sh
	bash tools/fetch_vulkan.sh .vulkan

# torch first: an unpinned torch pulled in by another package would be a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: setup
	mkdir -p runs && $(PY) scripts/eval_filter.py --json runs/eval_filter.json --curve runs/filter_tradeoff.png < /dev/null

test: setup
	$(PY) -m ruff check tmsp tmsp_gym agents scripts tests
	$(PY) -m mypy
	$(PY) -m pytest -q tests < /dev/null

lint: setup
	$(PY) -m ruff check tmsp tmsp_gym agents scripts tests
	$(PY) -m mypy
