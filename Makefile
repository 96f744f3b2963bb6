# l2cds-jax: every target builds .venv from pyproject.toml when it is missing or stale.
PY      := .venv/bin/python
STAMP   := .venv/.installed
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.jax_cache
export MUJOCO_GL ?= egl
export XLA_FLAGS ?= --xla_force_host_platform_device_count=1

WORKDIR ?= runs/walker_ostrich

.PHONY: setup test test-slow train-walker-ostrich train-walker-pendulum wedges policies ablation bench clean-venv

setup: $(STAMP)

$(STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest

test-slow: $(STAMP)
	$(PY) -m pytest -m slow

train-walker-ostrich: $(STAMP)
	$(PY) -m l2cds_jax.pipeline walker_ostrich --workdir $(WORKDIR) $(if $(FULL),--full,)

bench: $(STAMP)
	$(PY) benchmarks/collect.py

clean-venv:
	rm -rf .venv
