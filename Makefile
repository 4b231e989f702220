# The README's two commands: `make demo` and `make test`. Both need only Python >= 3.10.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DENSITY ?= high
STAMP := $(VENV)/.installed

.PHONY: demo demo-expert test lint models bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m sim demo --models models/default --density $(DENSITY) --routes eval

demo-expert: $(STAMP)
	$(PY) -m sim run --policy expert --density high --routes eval --episodes 6 --trajectories runs/expert/trajectories.json
	$(PY) -m sim plot --run runs/expert/trajectories.json --routes eval --out runs/expert/trajectories.png

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q -p no:cacheprovider

# Reproduce models/default from scratch (docs/models.md): expert data from the twin, imitation
# learning (round 1, exported to runs/round1), one DAgger round (round 1's cloud policy drives,
# the expert labels; round 2 warm-starts from round 1 on both data sets), export, verification,
# evaluation on the held-out routes (figures go into the bundle's manifest).
models: $(STAMP)
	$(PY) -m offboard collect --episodes 96 --densities low,medium,high,crowd --routes train --out data/expert --every 2 --steer-noise 0.05 --workers 2
	$(PY) -m offboard train-policies --data data/expert --out runs/round1 --epochs-cloud 10 --epochs-local 8 --epochs-cloud-raw 4 --augment flip=0.5
	$(PY) -m offboard export --checkpoints runs/round1 --out runs/round1
	$(PY) -m offboard collect --episodes 48 --densities low,medium,high,crowd --routes train --out data/dagger1 --seed 1000 --every 2 --steer-noise 0.05 --driver runs/round1 --beta 0.5 --workers 2
	$(PY) -m offboard train-policies --data data/expert --extra-data data/dagger1 --init runs/round1 --out models/default --epochs-cloud 4 --epochs-local 8 --epochs-cloud-raw 0 --augment flip=0.5
	$(PY) -m offboard export --checkpoints models/default --out models/default
	$(PY) -m offboard verify-models models/default --json
	$(PY) -m offboard evaluate-models models/default --episodes 20 --workers 2

lint: $(STAMP)
	$(PY) -m ruff check .

bench: $(STAMP)
	$(PY) -m sim bench --density high --steps 500
	$(PY) -m sim bench --density low --steps 500
	$(PY) -m sim bench --density crowd --steps 500

clean:
	rm -rf $(VENV) build *.egg-info
