# The two commands of README.md. Both build .venv/ from the project's own files first.
.PHONY: demo test lint setup bench interop libero

setup:
	@scripts/setup_env.sh

demo: setup
	.venv/bin/ervla demo --out runs/demo

test: setup
	.venv/bin/ruff check src tests benchmarks scripts
	.venv/bin/ruff format --check src tests benchmarks scripts
	.venv/bin/python -m pytest -q

lint: setup
	.venv/bin/ruff check --fix src tests benchmarks scripts
	.venv/bin/ruff format src tests benchmarks scripts

bench: setup
	.venv/bin/python benchmarks/io.py
	.venv/bin/python benchmarks/stats.py
	.venv/bin/python benchmarks/inference.py
	.venv/bin/python benchmarks/sim.py
	.venv/bin/python benchmarks/annotate.py
	.venv/bin/python benchmarks/train.py
	.venv/bin/python benchmarks/eval.py

# Cross-check against lerobot itself (separate environment, not part of `make test`: ~85 s, ~6 GB once).
interop: setup
	@scripts/setup_interop.sh
	ERVLA_LEROBOT_PYTHON=.interop/lerobot-venv/bin/python .venv/bin/python -m pytest -q -m interop tests/data/test_lerobot_interop.py

# LIBERO / LIBERO-PRO adapter tests in their own environment (.libero/venv, mujoco 3.17; ~5 min, ~3.5 GB once).
libero:
	@scripts/setup_libero.sh
	LIBERO_CONFIG_PATH=$(CURDIR)/.libero/config .libero/venv/bin/python -m pytest -q -m libero tests/libero
