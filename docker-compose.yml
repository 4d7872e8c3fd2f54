# DREUS: the swarm as containers, one process per service, all talking over the Zenoh router.
#
#   make compose-up        # builds the image, starts the stack, waits on the healthchecks, prints the REST URL
#   make compose-down      # stops it and removes its containers, network and volume
#
# or by hand (the db refuses to start without API tokens; `dreus db token` makes one):
#
#   DREUS_DB_TOKENS="ops:admin:$(dreus db token),team:reader:$(dreus db token)" docker compose up --build
#
# One mission: the env service exits when its episodes are done (add `--abort-on-container-exit
# --exit-code-from env` to stop the rest then). DREUS_MISSION (default m1) names the mission.
# The swarm database (db) serves its REST API on http://localhost:8080 (OpenAPI at /docs).
#
# The image (deploy/Dockerfile) is built FROM ${DREUS_BASE:-python:3.11-slim}; a machine that reaches no
# image registry makes a local base with `make docker-base` and sets DREUS_BASE=dreus-base:bookworm
# (make compose-up does both by itself). pip's CA bundle, where the machine needs one, is passed to the
# build as a secret, never stored in the image: the file PIP_CERT names (default: the system bundle).
# DREUS_TORCH_INDEX=https://download.pytorch.org/whl/cpu builds the CPU-only torch (a much smaller image).
#
# UAVs: one `uav` service, replicas of one command: each replica leases a free block of
# ${DREUS_UAV_BLOCK:-5} UAV ids over the bus (`dreus uav --ids auto`, services/uav/lease.py), so every UAV
# of the preset is flown once whatever the number of replicas; a replica that finds no free block stands by
# as a spare and takes over the block of one that dies. The small preset's 10 UAVs: 2 replicas of 5 (the
# default), or `DREUS_UAV_BLOCK=3 docker compose up --scale uav=4` (blocks 0-2, 3-5, 6-8, 9).
# Perception: the env renders every UAV's camera; perception (the queue manager) hands the frames to the
# stage workers and sends the sightings to the db through its outbox. `detector` may be scaled too
# (`--scale detector=2`): its `--replica auto` gives each replica its own number (from its host name).
# On a 2-core machine the detector keeps up with a few % of the frames (the queue manager drops the rest,
# newest kept): the cameras, the learners and the detector share the cores.

name: dreus

# Shared by the client services (everything but the router).
x-client-env: &client-env
  DREUS_ROUTER: tcp/router:7447
  DREUS_MISSION: ${DREUS_MISSION:-m1}

# Healthcheck probe: opens a bus session through the router (DREUS_ROUTER; the router's own
# container has none set and so probes tcp/127.0.0.1:7447) and, given ROLE IDS (e.g. `uav 0-4`),
# succeeds only when every such liveliness token dreus/{mission}/alive/ROLE/ID is on the bus.
x-probe: &probe |-
  import sys
  from services.common.bus import Bus, BusConfig
  role, ids = (sys.argv[1:] + ["router", "0"])[:2]
  lo, _, hi = ids.partition("-")
  need = {str(i) for i in range(int(lo), int(hi or lo) + 1)}
  with Bus(BusConfig.from_env(wait_s=0), "probe", role) as bus:
      sys.exit(0 if role == "router" or need <= bus.alive(role) else 1)

# A UAV replica's healthcheck: its --ready-file says which ids it flies (healthy once their liveliness
# tokens are on the bus) or `spare` (healthy: standing by for a block that frees up).
x-uav-probe: &uav-probe |-
  import sys
  from pathlib import Path
  from services.common.bus import Bus, BusConfig
  ready = Path("/tmp/uav.ready")
  text = ready.read_text().strip() if ready.exists() else ""
  if text in ("", "spare"):
      sys.exit(0 if text else 1)
  need = set()
  for part in text.split(","):
      lo, _, hi = part.partition("-")
      need.update(str(i) for i in range(int(lo), int(hi or lo) + 1))
  with Bus(BusConfig.from_env(wait_s=0), "probe", "uav") as bus:
      sys.exit(0 if need <= bus.alive("uav") else 1)

# The database's healthcheck: its /readyz answers 200 (on the bus, writer running, database reachable).
x-readyz: &readyz |-
  import sys, urllib.request
  sys.exit(0 if urllib.request.urlopen("http://127.0.0.1:8080/readyz", timeout=5).status == 200 else 1)

# What every service has: the one image, built from deploy/Dockerfile.
x-dreus: &dreus
  image: dreus:${DREUS_TAG:-local}
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      BASE: ${DREUS_BASE:-python:3.11-slim}
      TORCH_INDEX: ${DREUS_TORCH_INDEX:-}
    secrets: [pip_cert]
  init: true
  stop_grace_period: 20s

services:
  router:
    <<: *dreus
    command: ["router", "--config", "deploy/zenoh/router.json5", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "python", "-c", *probe]
      interval: 10s
      timeout: 10s
      retries: 6
      start_period: 20s

  aggregator:
    <<: *dreus
    command: ["aggregator", "--aggregator", "fedavg", "--state", "/data/aggregator.pt"]
    environment: *client-env
    volumes:
      - dreus-data:/data
    restart: on-failure
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", *probe, "aggregator", "0"]
      interval: 10s
      timeout: 10s
      retries: 6
      start_period: 30s

  # UAV processes: every replica leases a free block of UAV ids (see the top of this file); waits for the
  # router and the aggregator (whose global model it starts rounds from).
  uav:
    <<: *dreus
    command: ["uav", "--ids", "auto", "--block", "${DREUS_UAV_BLOCK:-5}", "--scenario", "small", "--k", "6",
              "--checkpoint", "deploy/models/small-fedavg.pt", "--ready-file", "/tmp/uav.ready"]
    environment: *client-env
    deploy:
      replicas: 2
    restart: on-failure
    depends_on:
      router:
        condition: service_healthy
      aggregator:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", *uav-probe]
      interval: 10s
      timeout: 10s
      retries: 6
      start_period: 60s

  # The shared swarm database: ingests sightings, cells, damage and UAV states from the bus into SQLite
  # (WAL, synchronous=FULL) on the runs volume and serves the REST API.
  db:
    <<: *dreus
    command: ["db", "serve", "--db", "sqlite:////data/dreus.sqlite", "--scenario", "small",
              "--host", "0.0.0.0", "--port", "8080"]
    environment:
      <<: *client-env
      DREUS_DB_TOKENS: ${DREUS_DB_TOKENS:?set DREUS_DB_TOKENS (name:role:token,...); see the comment at the top}
    volumes:
      - dreus-data:/data
    ports:
      - "8080:8080"
    restart: on-failure
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", *readyz]
      interval: 10s
      timeout: 10s
      retries: 6
      start_period: 20s

  # The perception chain's queue manager: per-UAV bounded queues, least-loaded dispatch to the stage
  # workers, tracking, and sightings through its outbox (on the runs volume) until the db acks them.
  perception:
    <<: *dreus
    command: ["perception", "manager", "--outbox", "/data/perception-outbox.sqlite"]
    environment: *client-env
    volumes:
      - dreus-data:/data
    restart: on-failure
    depends_on:
      router:
        condition: service_healthy
      db:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", *probe, "perception", "0"]
      interval: 10s
      timeout: 10s
      retries: 6
      start_period: 30s

  # Stage workers (models load in a few seconds; they announce themselves to the manager).
  detector:
    <<: *dreus
    command: ["perception", "worker", "--stage", "detect", "--replica", "auto", "--threads", "2"]
    environment: *client-env
    restart: on-failure
    depends_on:
      router:
        condition: service_healthy
      perception:
        condition: service_healthy

  face:
    <<: *dreus
    command: ["perception", "worker", "--stage", "face", "--replica", "0", "--threads", "1"]
    environment: *client-env
    restart: on-failure
    depends_on:
      router:
        condition: service_healthy
      perception:
        condition: service_healthy

  emotion:
    <<: *dreus
    command: ["perception", "worker", "--stage", "describe", "--replica", "0", "--threads", "1"]
    environment: *client-env
    restart: on-failure
    depends_on:
      router:
        condition: service_healthy
      perception:
        condition: service_healthy

  # The world: starts its episodes once every UAV is on the bus, exits 0 when they are done. Covered
  # cells and damage assessments go through its outbox (on the runs volume) until the db acks them;
  # every UAV's camera frame goes to perception.
  env:
    <<: *dreus
    command: ["env", "--scenario", "small", "--episodes", "12", "--deadline-ms", "500",
              "--wait-uavs", "120", "--outbox", "/data/env-outbox.sqlite", "--camera"]
    environment: *client-env
    volumes:
      - dreus-data:/data
    restart: "no"
    depends_on:
      router:
        condition: service_healthy
      db:
        condition: service_healthy
      perception:
        condition: service_healthy
      aggregator:
        condition: service_healthy
      uav:
        condition: service_healthy

# pip's CA bundle for the image build (a build secret: mounted in the pip step only, never in a layer).
secrets:
  pip_cert:
    file: ${PIP_CERT:-/etc/ssl/certs/ca-certificates.crt}

volumes:
  # Runs volume: the aggregator's state (/data/aggregator.pt), the database file and the outboxes.
  dreus-data:
