# DREUS. `make run` and `make test` set everything up on first use.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed-stamp
OUT     ?= runs/quickstart

.PHONY: install run test bench lint compose-check clean

install: $(STAMP)

# Re-installs only when the pins or the project metadata change (a no-op otherwise).
$(STAMP): requirements.lock pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check -r requirements.lock
	$(BIN)/python -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $(STAMP)

## run: evaluate the shipped trained swarm on the small preset beside the baselines; picture + metrics
run: install
	$(BIN)/dreus evaluate --checkpoint deploy/models/small-fedavg.pt --scenario small --episodes 3 --seed 0 \
		--out $(OUT) --picture

test: install
	$(BIN)/python -m pytest -q -n 2 --durations=10

bench: install
	$(BIN)/python -m bench.env_bench --out bench/results/env.json
	$(BIN)/python -m bench.train_bench --out bench/results/train.json

lint: install
	$(BIN)/ruff check services tests bench

clean:
	rm -rf $(VENV) runs .pytest_cache
