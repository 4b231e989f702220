# The README's two commands: `make demo` and `make test`. Both need only Python >= 3.10.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo demo-expert test lint models bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m onboard demo --models models/default --density high --routes eval

demo-expert: $(STAMP)
	$(PY) -m sim run --policy expert --density high --routes eval --episodes 6 --trajectories runs/expert/trajectories.json
	$(PY) -m sim plot --run runs/expert/trajectories.json --routes eval --out runs/expert/trajectories.png

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q -p no:cacheprovider

lint: $(STAMP)
	$(PY) -m ruff check .

bench: $(STAMP)
	$(PY) -m sim bench --density high --steps 500
	$(PY) -m sim bench --density low --steps 500
	$(PY) -m sim bench --density crowd --steps 500

clean:
	rm -rf $(VENV) build *.egg-info
