# Quick start: `make demo` runs the main job, `make test` the tests; both set up .venv first.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo grids test lint bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[paper,test]'
	touch $@

# PyTorch (CPU) is a test-only reference for the imported AlexNet weights; its tests skip without it.
$(VENV)/.torch: $(VENV)/.installed
	$(PY) -m pip install --quiet torch==2.13.0 || echo "PyTorch not installable here: the reference-forward-pass tests will skip"
	touch $@

# The main job: the paper's experiments at small scale on the built-in Tango (report in results/small/).
demo: $(VENV)/.installed
	$(VENV)/bin/jaxpose reproduce --scale small --out results/small

grids: $(VENV)/.installed
	$(VENV)/bin/jaxpose grids

lint: $(VENV)/.installed
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

# One worker more than the cores (at most 4): a worker waiting on a subprocess, a file sync or a sleep leaves its
# core to the extra one (on 2 cores, 2 workers kept 1.65 cores busy and 3 kept 1.95). Each test module stays on one
# worker, so its module-scoped fixtures run once.
WORKERS ?= $(shell $(PYTHON) -c "import os; n = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count(); print(min((n or 1) + 1, 4))")
test: lint $(VENV)/.torch
	$(PY) -m pytest -q -n $(WORKERS) --dist loadscope

bench: $(VENV)/.installed $(VENV)/.torch
	$(PY) -m pip install --quiet pyrender
	$(PY) bench/bench_assign.py
	$(PY) bench/bench_thomson.py
	PYOPENGL_PLATFORM=egl $(PY) bench/bench_render.py
	$(PY) bench/bench_train.py
	$(PY) bench/bench_head.py
	$(PY) bench/bench_trunk_layers.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
