# The README's two commands: `make demo` and `make test`. Both need only Python >= 3.10.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DENSITY ?= crowd
STAMP := $(VENV)/.installed

.PHONY: demo demo-expert test test-sitl test-base-install test-kills lint models router routers \
	router-ppo selective crossq baselines paper-tables bench clean venv triton-venv kserve-venv \
	test-triton test-kserve teleop-roundtrip test-roundtrip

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

# Four pytest processes (pytest-xdist), a test file each at a time: many tests wait on real
# processes (the twin, the cloud server, the bridge's timers), so four overlap on two cores.
TEST_WORKERS ?= 4
test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q -p no:cacheprovider -n $(TEST_WORKERS) --dist loadfile

# The bridge against real ArduPilot Rover firmware (SITL in ../shared/peers/ardupilot-sitl, or
# UNILCD_SITL_DIR): each test skips with the reason when it is absent. About 8 min (two SITLs boot
# in parallel, ~45 s; the rest is driving in real time).
test-sitl: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider -m sitl tests/sitl tests/sim/test_rover_script.py -s

# The car's install (pyproject's base dependencies, no extras) in a fresh venv from the registry:
# `onboard drive --help` and one tick against a fake vehicle (minutes: it downloads the wheels).
test-base-install: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider -m baseinstall tests/base_install

# SIGKILL a checkpointing learner at 100 random moments; every resume must be one whole
# checkpoint (opt-in: each kill restarts a torch process, minutes on 2 cores)
KILLS ?= 100
test-kills: $(STAMP)
	UNILCD_KILLS=$(KILLS) $(PY) -m pytest -q -p no:cacheprovider -m optin tests/onboard/test_checkpoint.py
	$(PY) -m pytest -q -p no:cacheprovider -m kills tests/sim/test_finetune.py

# A car owner's walk without hardware (docs/real-car.md): the twin's expert drives 20 simulated
# minutes over the real MAVLink bus (`onboard drive --teleop scripted`), then dataset --from-mcap,
# train-policies (from models/default), export, verify-models, and NS of the new heads against
# models/default's on the same evaluation episodes at High (about 40 min on 2 shared cores).
TELEOP_MINUTES ?= 20
teleop-roundtrip: $(STAMP)
	$(PY) -m offboard teleop-roundtrip --minutes $(TELEOP_MINUTES) --episodes 8 --workers 2 --json

# The same at 0.3 minutes and 1 epoch per head (opt-in: about 4 min on 2 cores)
test-roundtrip: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider -m roundtrip tests/offboard/test_teleop_roundtrip.py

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

# The shipped router (docs/router.md): in the twin through the car's loop, k = 4 plus the stall
# clock, High and Crowd: imitation of the patient-go teacher (the patient probe's schedule, asking
# only where the cloud would say go: privileged, the twin only), 40k teacher steps and 2 DAgger
# rounds of 40k in which the router drives; PPO from there with the paper's reward lowered ENS
# on the training routes at every length tried, so it ships with 0 PPO steps
# (ROUTER_PPO_STEPS=100000 makes the PPO fine-tune); into models/default, margin picked, verified.
ROUTER_PPO_STEPS ?= 0
router: $(STAMP)
	$(PY) -m offboard train-router --models models/default --warm-start patient-go --stall-clock --warm-start-steps 40000 --dagger-rounds 2 --timesteps $(ROUTER_PPO_STEPS) --envs 2 --density high,crowd --history 4 --out runs/router --install
	$(PY) -m offboard verify-models models/default --json

# PPO fine-tuning of the shipped router from its own weights, by the best recipe measured
# (docs/router.md, "Sampling around the car's decision..."): the decision margin folded into the
# cloud logit, the ens reward, critic-only for 10k steps, then the actor's learning rate warmed
# over 10k, clip 0.1, target KL 0.02, a KL anchor to the warm start at 1.0 decaying to 0 at 400k
# (0.4 at the end), 4 twins at Crowd; then its last checkpoint, chosen before it is scored,
# against the warm start on 48 paired validation episodes, and the plot (runs/router-ppo/).
# `router-progress --install STEPS` ships it only if that interval lies above 0; no run has yet
# (docs/router.md). ROUTER_FT_FLAGS=--privileged-critic adds the asymmetric critic.
ROUTER_FT_STEPS ?= 240000
ROUTER_FT_FLAGS ?=
router-ppo: $(STAMP)
	$(PY) -m offboard train-router --models models/default --init-from models/default/checkpoints --fold-margin bundle --reward ens --stall-clock --history 4 --density crowd --timesteps $(ROUTER_FT_STEPS) --envs 4 --n-steps 512 --critic-steps 10000 --lr-warmup-steps 10000 --learning-rate 1e-4 --clip-range 0.1 --target-kl 0.02 --ent-coef 0 --anchor-coef 1.0 --anchor-decay-steps 400000 --checkpoint-every 40000 --out runs/router-ppo --no-progress $(ROUTER_FT_FLAGS)
	$(PY) -m offboard router-progress --run runs/router-ppo --models models/default --density crowd --episodes 24 --steps $(ROUTER_FT_STEPS) --workers 2 --out runs/router-ppo/progress.json --plot runs/router-ppo/progress.png

# What `make paper-tables` compares against (docs/results.md): the ablation routers, the
# selective-query baseline, and the CrossQ warm start of on-car fine-tuning.
routers: $(STAMP)
	$(PY) -m offboard train-router --models models/default --warm-start patient-go --stall-clock --warm-start-steps 40000 --dagger-rounds 2 --timesteps $(ROUTER_PPO_STEPS) --envs 2 --density high,crowd --history 0 --out runs/router-k0 --install --install-as unilcd
	$(PY) -m offboard train-router --models models/default --timesteps 150000 --envs 2 --density high,crowd --reward additive --out runs/router-additive --install --install-as unilcd-additive
	$(PY) -m offboard train-router --models models/default --timesteps 150000 --envs 2 --density high,crowd --condition wifi --network --out runs/router-network --install --install-as unilcd-network

selective: $(STAMP)
	$(PY) -m offboard train-selective-query --models models/default

crossq: $(STAMP)
	$(PY) -m offboard train-router --algo crossq --models models/default --timesteps 60000 --envs 1 --density high,crowd --out runs/router-crossq --install

# Every baseline tuned on the validation split with the router's margin budget (tune-router's
# episodes, seed base and densities): periodic 2..30, the LiDAR and selective-query threshold
# grids grown until their peak is inside (offboard/tune_baselines.py); picks into the manifest.
baselines: $(STAMP)
	$(PY) -m offboard tune-baselines --models models/default --workers 2

# docs/results.md and docs/results/*.png|json from the shipped bundle (sim/paper_tables.py) on the
# evaluation split: 30 episodes x 2 seed bases = 60 per table (`make paper-tables EPISODES=10`
# for a quicker look);
# `make paper-tables REUSE=1` keeps the rows whose bundle files are unchanged (after `make router`:
# only the router's rows and random's run again)
EPISODES ?= 30
SEEDS ?= 0,1
REUSE ?= 0
paper-tables: $(STAMP)
	$(PY) -m sim paper-tables --models models/default --out docs/results.md --plots docs/results --episodes $(EPISODES) --seeds $(SEEDS) --workers 2 $(if $(filter 1,$(REUSE)),--reuse)

# The fleet's cloud (docs/fleet.md). A real tritonserver (nvidia-pytriton's wheel bundles one with
# the python backend; numpy < 2) and the kserve SDK (protobuf < 7) cannot share the project's venv:
# each gets its own; the tests run in the project's venv and find them (offboard/serving/tritonserver.py).
TRITON_VENV := .venv-triton
KSERVE_VENV := .venv-kserve

$(TRITON_VENV)/.installed:
	$(PYTHON) -m venv $(TRITON_VENV)
	$(TRITON_VENV)/bin/pip install -q 'nvidia-pytriton>=0.5' 'onnxruntime>=1.17'
	touch $@

$(KSERVE_VENV)/.installed:
	$(PYTHON) -m venv $(KSERVE_VENV)
	$(KSERVE_VENV)/bin/pip install -q 'kserve>=0.13'
	touch $@

triton-venv: $(TRITON_VENV)/.installed
kserve-venv: $(KSERVE_VENV)/.installed

test-triton: $(STAMP) $(TRITON_VENV)/.installed
	UNILCD_TRITON_VENV=$(abspath $(TRITON_VENV)) $(PY) -m pytest -q -p no:cacheprovider -m triton -rs tests/offboard/serving

test-kserve: $(STAMP) $(KSERVE_VENV)/.installed
	UNILCD_KSERVE_PYTHON=$(abspath $(KSERVE_VENV))/bin/python $(PY) -m pytest -q -p no:cacheprovider -m kserve -rs tests/offboard/serving

lint: $(STAMP)
	$(PY) -m ruff check .

bench: $(STAMP)
	$(PY) -m sim bench --density high --steps 500
	$(PY) -m sim bench --density low --steps 500
	$(PY) -m sim bench --density crowd --steps 500

clean:
	rm -rf $(VENV) $(TRITON_VENV) $(KSERVE_VENV) build *.egg-info
