# One-command set-up: `make demo` and `make test` install everything on a fresh machine first.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint clean-venv

setup: $(STAMP) .vulkan/lvp_icd.json

.vulkan/lvp_icd.json: tmsp_gym/fetch_vulkan.sh
	bash tools/setup_system.sh
	bash tmsp_gym/fetch_vulkan.sh .vulkan

# Exact versions from constraints.txt (pyproject.toml has ranges). torch first: an unpinned torch
# pulled in by another package would be a multi-GB CUDA build. The bytecode is compiled after, on
# every core (pip compiles package by package on one); torch's one Python 3.12 file is left out.
$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q --no-compile -c constraints.txt torch
	$(PY) -m pip install -q --no-compile -c constraints.txt -e '.[dev]'
	$(PY) -m compileall -q -j 0 -x py312_intrinsics $(VENV)/lib > /dev/null
	touch $(STAMP)

demo: setup
	mkdir -p runs && $(PY) scripts/eval_filter.py --env-ids TMSPPick-v1 TMSPPlace-v1 TMSPPush-v1 --policies noisy_expert bc \
		--workers 2 --json runs/eval_filter.json --curve runs/filter_tradeoff.png < /dev/null

# The sources are compiled first: where PYTHONDONTWRITEBYTECODE is set, every process the tests start
# would compile the packages again on import (half a second each).
test: setup
	$(PY) -m ruff check tmsp tmsp_gym agents scripts tests
	$(PY) -m mypy
	$(PY) -m compileall -q tmsp tmsp_gym agents scripts tests > /dev/null
	$(PY) -m pytest -q -n 2 --dist loadgroup tests < /dev/null

lint: setup
	$(PY) -m ruff check tmsp tmsp_gym agents scripts tests
	$(PY) -m mypy
