# Two commands on a fresh machine: `make demo` and `make test`.
VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
STAMP := $(VENV)/.deepi2p-installed

export WANDB_MODE ?= offline

.PHONY: install demo test test-fast lint docs clean-venv

install: $(STAMP)

# Reinstall when the dependencies change; constraints.txt pins a torch /
# torchvision pair that imports together.
$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev,baselines]'
	$(PY) -c "import torchvision.ops, kornia, lightning; from deepi2p.solvers.clouds import open3d; open3d(); print('torch / torchvision / kornia / open3d import together')"
	touch $@

demo: $(STAMP)
	$(VENV)/bin/deepi2p demo

test: $(STAMP)
	WANDB_MODE=disabled $(PY) -m pytest -q

test-fast: $(STAMP)
	WANDB_MODE=disabled $(PY) -m pytest -q -m "not slow"

# ruff's settings: pyproject.toml's [tool.ruff]
LINTED := deepi2p tests benchmarks

lint: $(STAMP)
	$(VENV)/bin/ruff check $(LINTED)
	$(VENV)/bin/ruff format --check $(LINTED)

# the API reference from the docstrings (Sphinx's settings: docs/api/conf.py); -W: a warning fails
docs: $(STAMP)
	$(PY) -m sphinx -W --keep-going -q -b html docs/api docs/api/_build/html

clean-venv:
	rm -rf $(VENV)
