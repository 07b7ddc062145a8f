# HEV energy-management workbench. Every target depends on `setup`, so each works alone on a fresh clone.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
WB := $(BIN)/workbench
PROFILE ?= paper
CONFIG ?=
WORKERS ?= 2
# bench-studies: 5 seeds with SB3 PPO beside the paper profile's 10 seeds with the vectorised trainer
TRAINERS ?= sb3:5,vectorised:10
STAMP := $(VENV)/.setup-stamp
TRAINER ?=
# TRAINER=sb3|vectorised sets the trainer of the studies' PPO agents and of the leaderboard's PPO, SAC
# and TD3 agents (the paper studies' and the leaderboard's paper profiles say vectorised, everything else
# SB3); the trainer is part of the registry keys, so give the same TRAINER again to resume or reuse those
# agents
TRAINER_SET = $(if $(TRAINER),--set ppo.trainer=$(TRAINER),)
STUDY_CONFIG = $(if $(CONFIG),--config $(CONFIG),) $(TRAINER_SET)

.DEFAULT_GOAL := help
.PHONY: help setup lock test lint format typecheck pytest clean data bench bench-data bench-env bench-dp bench-yardstick \
	bench-train bench-offpolicy bench-activations bench-controller bench-equivalence bench-studies study-source-count study-target-inclusion study-transfer study-cross-vehicle study-clone-transfer study-cross-vehicle-clone tune studies leaderboard \
	figures dashboard ui optuna-dashboard baselines

help: ## List the targets
	@awk 'BEGIN {FS = ":.*## "} /^[a-zA-Z_-]+:.*## / {printf "  \033[36m%-24s\033[0m %s\n", $$1, $$2}' $(MAKEFILE_LIST)

# Installs come from requirements.lock (every dependency pinned with its hashes, resolved by uv);
# `make lock` re-resolves it. torch's CPU build lies in /opt/wheels on the project machines.
UV_VERSION := 0.13.15
UV := $(BIN)/uv
FIND_LINKS := $(if $(wildcard /opt/wheels),--find-links /opt/wheels,)
export UV_LINK_MODE := copy

$(UV):
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet "uv==$(UV_VERSION)"

$(STAMP): pyproject.toml requirements.lock | $(UV)
	@$(PY) workbench/lockcheck.py check
	$(UV) pip install --quiet --python $(BIN)/python --require-hashes $(FIND_LINKS) -r requirements.lock
	$(UV) pip install --quiet --python $(BIN)/python --no-deps -e .
	@# Debian's chromium serves kaleido (PNG export) and the page tests; installed where root apt can.
	@if ! command -v chromium >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "setup: installing Debian's chromium (PNG export, page tests)"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
	      || echo "setup: could not install chromium: PNG export and page tests will be skipped"; \
	  else echo "setup: no chromium (and no root apt): PNG export and page tests will be skipped"; fi; \
	fi
	@touch $(STAMP)

setup: $(STAMP) ## Create .venv and install the project with the dev extra (quick when already done)

lock: $(UV) ## Re-resolve every dependency (newest allowed by pyproject.toml) into requirements.lock, hashed
	$(UV) pip compile pyproject.toml --extra dev --generate-hashes --python-version 3.11 $(FIND_LINKS) \
	  --quiet -o requirements.lock
	$(PY) workbench/lockcheck.py stamp

lint: setup ## ruff check and format check
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: setup ## Format the code with ruff
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

typecheck: setup ## mypy (strict) on workbench/
	$(BIN)/mypy

pytest: data ## Run the test suite only (fetches and ingests the data first)
	$(BIN)/pytest -n 2 --dist loadfile

test: lint typecheck pytest ## ruff + mypy + pytest (the CI command)

data: setup ## Fetch the embedded TSDC data, ingest it and check the pool manifest
	$(WB) data fetch
	$(WB) data ingest
	$(WB) data check-pool

baselines: data ## DP, ECMS, A-ECMS and rule-based on the pool and certification cycles, logged to MLflow
	$(WB) baseline all

bench: bench-data bench-env bench-dp bench-yardstick bench-train ## Run every benchmark

bench-data: data ## Benchmark: ingest of the whole CMAP subset
	$(BIN)/python -m workbench.bench data

bench-env: setup ## Benchmark: single and batched env steps per second
	$(BIN)/python -m workbench.bench env

bench-dp: setup ## Benchmark: DP on an 1800 s cycle (SOC step 0.001, 1 Nm torque step)
	$(BIN)/python -m workbench.bench dp

bench-yardstick: setup ## Benchmark: the yardstick per evaluated trajectory, cold and cached (1800 s cycle)
	$(BIN)/python -m workbench.bench yardstick

bench-train: data ## Benchmark: PPO training throughput, SB3 (batched env, DummyVecEnv) vs the vectorised trainer (K = 5, 10)
	$(BIN)/python -m workbench.bench train

bench-offpolicy: data ## Benchmark: TD3 (ALGO=sac: SAC) training wall-clock, K = 5 agents one by one (SB3) vs one vectorised group
	$(BIN)/python -m workbench.bench offpolicy --algo $(or $(ALGO),td3)

bench-activations: data ## Benchmark: the stacked trainers' tanh, torch's kernel vs numpy's, alone and in PPO, TD3 and SAC training
	$(BIN)/python -m workbench.bench activations

bench-controller: data ## Benchmark: per-decision latency of the exported ONNX policy (onnxruntime) beside torch, SB3 predict, A-ECMS and the rule
	$(BIN)/python -m workbench.bench controller

bench-equivalence: data ## Benchmark: the vectorised trainer learns as SB3 PPO does (paired TOST over 5 seeds, paper and tuned)
	$(BIN)/python -m workbench.bench.equivalence

bench-studies: data ## Benchmark: wall-clock of the paper studies per trainer, where the time goes (PROFILE, TRAINERS=sb3:5,vectorised:10, STORES=dir to resume across sessions)
	$(BIN)/python -m workbench.bench studies --profile $(PROFILE) --workers $(WORKERS) --trainers $(TRAINERS) $(if $(STORES),--stores $(STORES))

study-source-count: data ## Study 4.1: 5/10/20 source cycles (PROFILE=quick|paper)
	$(WB) study run source_count --profile $(PROFILE) --workers $(WORKERS) $(STUDY_CONFIG)

study-target-inclusion: data ## Study 4.2: 20 SDC including vs excluding the targets (PROFILE=quick|paper)
	$(WB) study run target_inclusion --profile $(PROFILE) --workers $(WORKERS) $(STUDY_CONFIG)

study-transfer: data ## Study 4.3: transfer vs from scratch over 100 episodes (PROFILE=quick|paper)
	$(WB) study run transfer_vs_scratch --profile $(PROFILE) --workers $(WORKERS) $(STUDY_CONFIG)

study-cross-vehicle: data ## Transfer across vehicles: paper and heavy-SUV targets from 3 source vehicles, and from scratch (PROFILE=quick|paper)
	$(WB) study run cross_vehicle --profile $(PROFILE) --workers $(WORKERS) $(STUDY_CONFIG)

study-clone-transfer: data ## Transfer with the DP clone expert: RL fine-tuning vs zero-shot vs scratch PPO (PROFILE=quick|paper)
	$(WB) study run clone_transfer --profile $(PROFILE) --workers $(WORKERS) $(STUDY_CONFIG)

study-cross-vehicle-clone: data ## Transfer across vehicles with the DP clone: cloned on one vehicle's DP, zero-shot on another (PROFILE=quick|paper)
	$(WB) study run cross_vehicle_clone --profile $(PROFILE) --workers $(WORKERS) $(STUDY_CONFIG)

tune: data ## Hyperparameter tuning of PPO with Optuna (PROFILE=quick|paper)
	$(WB) study run tune_ppo --profile $(PROFILE) --workers $(WORKERS) $(STUDY_CONFIG)

studies: study-source-count study-target-inclusion study-transfer ## All three paper studies

leaderboard: data ## Rank DP, ECMS, A-ECMS, the rule and the learned strategies on targets, held-out and certification cycles (PROFILE=quick|paper, TRAINER=vectorised, VEHICLE=name or path)
	$(WB) leaderboard --profile $(PROFILE) --workers $(WORKERS) $(if $(TRAINER),--trainer $(TRAINER),) $(if $(VEHICLE),--vehicle $(VEHICLE),)

figures: setup ## Regenerate the paper's figures of finished studies into dashboards/ (STUDY=name)
	$(WB) figures build $(if $(STUDY),--study $(STUDY),)

dashboard: setup ## Serve dashboards/ on 127.0.0.1
	$(WB) figures serve

ui: setup ## Start the MLflow UI on 127.0.0.1 and print the URL
	$(WB) ui

optuna-dashboard: setup ## Start Optuna's dashboard on 127.0.0.1 for a study storage (STORAGE=url or journal file)
	$(WB) optuna-dashboard $(if $(STORAGE),--storage $(STORAGE),)

clean: ## Remove caches, the venv and generated files (keeps data/raw)
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .hypothesis build dist *.egg-info
	find . -name __pycache__ -type d -prune -exec rm -rf {} +

# The documentation site (mkdocs-material, from requirements.lock): docs/reference/ is generated from the
# code, then the site is built with --strict (a broken link or a page missing from the nav fails).
DOCS_PORT ?= 8000
.PHONY: docs docs-serve

docs: setup ## Regenerate docs/reference/ from the code, then build the site strictly into site/
	$(WB) docs reference
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

docs-serve: setup ## Serve the docs site on 127.0.0.1 with live reload (DOCS_PORT=8000)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs serve --dev-addr 127.0.0.1:$(DOCS_PORT)

.PHONY: report
report: setup ## Render studies/published/*.json into docs/results/ and the README's results table (CHECK=1: only check)
	$(WB) report $(if $(CHECK),--check,)
