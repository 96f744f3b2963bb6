# l2cds-jax: every target builds .venv from pyproject.toml when it is missing or stale.
PY      := .venv/bin/python
STAMP   := .venv/.installed
export MUJOCO_GL ?= egl

# WORKDIR=DIR overrides an experiment's run directory; FULL=1 runs the paper's scale; SEEDS=N
# trains N seeds of it together (members s0 ..., each scored on its own).
PIPELINE_FLAGS := $(if $(FULL),--scale full,) $(if $(SEEDS),--seeds $(SEEDS),)

.PHONY: setup test test-slow train-walker-ostrich train-walker-pendulum wedges policies ablation bench clean-venv

setup: $(STAMP)

PYTHON ?= python3

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "l2cds-jax needs Python 3.11 (jax 0.9.2 + brax 0.14.2); set PYTHON=python3.11")'
	$(PYTHON) -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# One process: two pytest-xdist workers on the 2 cores took as long (757 s against about 780 s)
# and 40 % more CPU time (each compiles what the other does).
test: $(STAMP)
	$(PY) -m pytest

test-slow: $(STAMP)
	$(PY) -m pytest -m slow

train-walker-ostrich: $(STAMP)
	.venv/bin/l2cds pipeline walker_ostrich --workdir $(or $(WORKDIR),runs/walker_ostrich) $(PIPELINE_FLAGS) --publish

bench: $(STAMP)
	$(PY) benchmarks/collect.py

clean-venv:
	rm -rf .venv

.PHONY: bench-train bench-scaling bench-members bench-ppo train-walker-ostrich-pendulum train-walker-pendulum-tempo outliers

# The wedges experiment (paper appendix C): writes runs/wedges/ and docs/wedges.png.
wedges: $(STAMP)
	.venv/bin/l2cds pipeline wedges --workdir $(or $(WORKDIR),runs/wedges) $(PIPELINE_FLAGS) --publish
	cp $(or $(WORKDIR),runs/wedges)/plots/wedges.png docs/wedges.png

bench-train: $(STAMP)
	.venv/bin/pip install --quiet torch==2.13.0
	$(PY) benchmarks/train_step.py

# 1 vs 2 forced host devices: the ablation's members and a lone run's batch (docs/scaling.md).
bench-scaling: $(STAMP)
	$(PY) benchmarks/scaling.py

# vmapped members against members one after another in one program (docs/benchmarks.md).
bench-members: $(STAMP)
	$(PY) benchmarks/members.py

# Env steps/s of the walking-policy env on MJX and on native MuJoCo (docs/benchmarks.md).
bench-ppo: $(STAMP)
	$(PY) benchmarks/ppo_env.py

train-walker-pendulum: $(STAMP)
	.venv/bin/l2cds pipeline walker_pendulum --workdir $(or $(WORKDIR),runs/walker_pendulum) $(PIPELINE_FLAGS) --publish

# Systems of another tempo: walker2d (20 steps a cycle) <-> pendulum16 and pendulum25, each with
# and without the per-system tempo (model.tempo), on the walker <-> pendulum recipe; collects what
# runs/tempo/data lacks, scores on the test states (seed 1000), writes experiments/results/tempo.md.
train-walker-pendulum-tempo: $(STAMP)
	$(PY) experiments/recipe_search.py --collect --data $(or $(WORKDIR),runs/tempo)/data \
	  --out $(or $(WORKDIR),runs/tempo) --split test --table-out experiments/results/tempo.md \
	  $(if $(SEEDS),--seeds $(SEEDS),) tempo16_plain tempo16 tempo25_plain tempo25

# Matching that tolerates outliers: the main pair on walker data with 10 % open-loop states, plain
# against trimmed NN (six variants, about 20 min each on 2 cores), and the outlier flags'
# precision/recall; collects what runs/outliers/data
# lacks, scores on the validation states (where the flags' factor is chosen) and then on the test
# states, and writes both tables to runs/outliers/table_{val,test}.md (ours, and what they show:
# experiments/results/outliers.md).
outliers: $(STAMP)
	for split in val test; do $(PY) experiments/outlier_runs.py --data $(or $(WORKDIR),runs/outliers)/data \
	  --out $(or $(WORKDIR),runs/outliers) --split $$split --table-out $(or $(WORKDIR),runs/outliers)/table_$$split.md \
	  || exit 1; done

train-walker-ostrich-pendulum: $(STAMP)
	.venv/bin/l2cds pipeline walker_ostrich_pendulum --workdir $(or $(WORKDIR),runs/walker_ostrich_pendulum) $(PIPELINE_FLAGS) --publish

ablation: $(STAMP)
	.venv/bin/l2cds pipeline ablation --workdir $(or $(WORKDIR),runs/ablation) $(PIPELINE_FLAGS) --publish

# Walking policies for the bipeds (brax PPO on native MuJoCo, two stages: walking, then the
# protocol's pushes), from scratch, then their evaluation on MJX without pushes
# (evaluation_walk.json, and the filmstrip and video) and with them (evaluation.json). Writes
# experiments/policies/<system>/ (checkpoint, walk/, config, COMMAND.txt) and
# docs/<system>_walking.{png,mp4}. The hyperparameters are in experiments/policies/ppo_<system>.py.
policies: $(STAMP)
	for s in walker2d ostrich2d; do \
	  .venv/bin/l2cds policy train --force --system $$s --out experiments/policies/$$s \
	    --command "make policies (l2cds policy train --system $$s --out experiments/policies/$$s)" || exit 1; \
	  $(MAKE) --no-print-directory evaluate-policy SYSTEM=$$s REPUBLISH=1 || exit 1; \
	done

# The evaluations of one shipped policy (SYSTEM=walker2d|ostrich2d): without pushes (JSON,
# filmstrip, video) and with them (JSON), into runs/policy_eval/SYSTEM/ (each run replaces the
# last there). REPUBLISH=1 (what `make policies` passes) writes them over the shipped ones instead:
# experiments/policies/SYSTEM/evaluation{_walk,}.json and docs/SYSTEM_walking.{png,mp4}.
EVAL_JSON = $(if $(REPUBLISH),experiments/policies/$(SYSTEM),runs/policy_eval/$(SYSTEM))
EVAL_FIGS = $(if $(REPUBLISH),docs,runs/policy_eval/$(SYSTEM))
evaluate-policy: $(STAMP)
	@test -n "$(SYSTEM)" || { echo "make evaluate-policy: give SYSTEM=walker2d or SYSTEM=ostrich2d" >&2; exit 2; }
	mkdir -p $(EVAL_JSON) $(EVAL_FIGS)
	.venv/bin/l2cds policy evaluate --system $(SYSTEM) --push-every 0 --force \
	  --json $(EVAL_JSON)/evaluation_walk.json \
	  --png $(EVAL_FIGS)/$(SYSTEM)_walking.png --mp4 $(EVAL_FIGS)/$(SYSTEM)_walking.mp4
	.venv/bin/l2cds policy evaluate --system $(SYSTEM) --force --json $(EVAL_JSON)/evaluation.json

# Every published result, one experiment after another (about 70 minutes on a 2-core CPU).
results: train-walker-ostrich train-walker-pendulum train-walker-ostrich-pendulum ablation wedges

.PHONY: evaluate-policy results

# The bipeds' reference gaits and servo feedforward, measured (docs/systems.md), and their filmstrips.
reference-gaits: $(STAMP)
	$(PY) experiments/reference_gaits.py --png-dir docs

.PHONY: reference-gaits

# Transfer (docs/transfer.md): walker2d -> ostrich2d and ostrich2d -> walker2d through the shipped
# model: retarget, train on the gait (the shipped PPO config: walking 8M steps, then pushes 6M),
# evaluate calm and pushed, the transferred states against the target's floor, the side-by-side
# video and the learning curves beside `make policies`' (the issue asks <= 1 hour each, 2-core CPU).
# Writes runs/transfer/<source>_to_<target>/ (TRANSFER_DIR=DIR overrides runs/transfer); a run cut
# off resumes at its stage; ROLLOUT=1 adds each direction's --rollout reference (<run>_rollout/).
transfer: $(STAMP)
	$(PY) experiments/transfer.py --out-root $(or $(TRANSFER_DIR),runs/transfer) $(if $(ROLLOUT),--rollout,)

.PHONY: transfer
