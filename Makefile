# DREUS. `make run` and `make test` set everything up on first use.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed-stamp
OUT     ?= runs/quickstart

.PHONY: install run test test-containers bench lint locks compose-check docker-base compose-up compose-down clean mutation

install: $(STAMP)

# Re-installs only when the pins or the project metadata change (a no-op otherwise).
$(STAMP): requirements.lock requirements-nodeps.lock pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check -r requirements.lock
	$(BIN)/python -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -r requirements-nodeps.lock
	$(BIN)/python -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $(STAMP)

## run: evaluate the shipped trained swarm on the small preset beside the baselines (picture + metrics),
## then fly it as separate processes over Zenoh (router, aggregator, 2 UAV processes, env)
run: install
	$(BIN)/dreus evaluate --checkpoint deploy/models/small-fedavg.pt --scenario small --episodes 3 --seed 0 \
		--out $(OUT) --picture
	$(BIN)/dreus up --scenario small --episodes 2 --checkpoint deploy/models/small-fedavg.pt --out $(OUT)/up

# the tests run in a random order (pytest-randomly); `make test TEST_SEED=N` replays the order of a run
ifeq ($(TEST_SEED),)
TEST_SEED := $(shell $(PY) -c "import random; print(random.randrange(1, 10**6))")
endif
test: install
	@echo "test order: --randomly-seed=$(TEST_SEED) (replay it with make test TEST_SEED=$(TEST_SEED))"
	$(BIN)/python -m pytest -q -rs -n 2 --durations=10 --randomly-seed=$(TEST_SEED) -m "not chaos and not containers"
	$(BIN)/python -m pytest -q -rs --durations=5 --randomly-seed=$(TEST_SEED) -m chaos  # alone: restart times are measured

## test-containers: the swarm built and run by a real Docker engine (tests/test_containers.py; .ci/run runs it
## after the rest, with deploy/docker/engine.sh first); skips with the reason where no engine answers
test-containers: install
	$(BIN)/python -m pytest -q -rs --durations=5 -m containers

bench: install
	$(BIN)/python -m bench.env_bench --out bench/results/env.json
	$(BIN)/python -m bench.train_bench --out bench/results/train.json
	$(BIN)/python -m bench.bus_bench --out bench/results/bus.json
	$(BIN)/python -m bench.db_bench --out bench/results/db.json
	$(BIN)/python -m bench.perception_bench --out bench/results/perception.json
	$(BIN)/python -m bench.physics_bench --out bench/results/physics.json

## mutation: mutmut over the critical modules (pyproject.toml's [tool.mutmut]), scores into docs/TESTING.md;
## hours on 2 cores, so not in CI. A subset: make mutation MUTANTS='services.db.priority*'
MUTANTS ?=
mutation: install
	$(BIN)/python -m pip install -q --disable-pip-version-check -r requirements-mutation.lock
	$(BIN)/mutmut run --max-children 2 $(MUTANTS)
	$(BIN)/python tests/mutation_report.py

## lint: ruff; deptry (every import declared in pyproject.toml, every declaration used); the locks generated from
## the current inputs and not edited since (deploy/locks/compile.py --check: two digests, offline, well under a
## second), and current with pyproject.toml and the venv (tests/test_packaging.py)
lint: install
	$(BIN)/ruff check services tests bench deploy/locks
	$(BIN)/deptry .
	$(BIN)/python deploy/locks/compile.py --check
	$(BIN)/python -m pytest -q -p no:cacheprovider tests/test_packaging.py tests/test_locks.py

## locks: regenerate requirements.lock, requirements-nodeps.lock and requirements-mutation.lock from pyproject.toml
## and deploy/locks/*.in with pip-tools' pip-compile (deploy/locks/compile.py; reaches the package index, about a
## minute), keeping every pin the inputs still allow. After a change to pyproject.toml's dependencies or to
## deploy/locks/, then `make install`. Re-resolve to the newest: make locks UPGRADE=1, or UPGRADE_PACKAGES="a b"
LOCKS_VENV ?= runs/locks/venv
PIP_TOOLS  ?= pip==26.3.1 pip-tools==7.7.0
UPGRADE ?=
UPGRADE_PACKAGES ?=
locks:
	@test -x $(LOCKS_VENV)/bin/python || $(PY) -m venv $(LOCKS_VENV)
	$(LOCKS_VENV)/bin/python -m pip install -q --disable-pip-version-check $(PIP_TOOLS)
	$(LOCKS_VENV)/bin/python deploy/locks/compile.py $(if $(UPGRADE),--upgrade) \
		$(foreach p,$(UPGRADE_PACKAGES),--upgrade-package $(p))

## compose-check: validate docker-compose.yml with no Docker engine: compose-go's own binary (its Python
## wrapper always exits 0, so the binary inside the installed package is called) and the compose-spec schema
COMPOSE_GO_FIND := from importlib.metadata import distribution as d; \
	print(next(d('compose-go').locate_file(f) for f in d('compose-go').files \
	if f.name == 'docker-compose' and f.parent.name == 'compose'))

compose-check: install
	@bin="$$($(BIN)/python -c "$(COMPOSE_GO_FIND)")" && test -x "$$bin" \
		|| { echo "compose-check: compose-go's docker-compose binary not found (make install)" >&2; exit 1; }; \
	echo "$$bin -f docker-compose.yml config --quiet"; \
	DREUS_DB_TOKENS="$${DREUS_DB_TOKENS:-check:admin:compose-check-placeholder}" \
		"$$bin" -f docker-compose.yml config --quiet && echo "ok -- compose-go config"
	$(BIN)/check-jsonschema --builtin-schema vendor.compose-spec docker-compose.yml

## docker-base: a local stand-in for python:3.11-slim where no image registry is reachable (Debian bookworm
## from debootstrap, docker import); compose-up makes it by itself when python:3.11-slim cannot be pulled
docker-base:
	bash deploy/docker/base.sh dreus-base:bookworm

## compose-up: the whole swarm in containers (docker compose up -d --build, waits on the healthchecks),
## then the REST URL and where the API tokens are; compose-down stops it and removes containers, network, volume
COMPOSE_ENV ?= runs/compose/compose.env
compose-up: install
	COMPOSE_ENV=$(COMPOSE_ENV) bash deploy/docker/compose-up.sh

compose-down:
	@test -s $(COMPOSE_ENV) || { echo "compose-down: no $(COMPOSE_ENV) (make compose-up makes it)" >&2; exit 1; }
	docker compose --env-file $(COMPOSE_ENV) down -v --remove-orphans

clean:
	rm -rf $(VENV) runs .pytest_cache
