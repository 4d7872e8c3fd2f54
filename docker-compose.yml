# DREUS: the swarm as containers, one process per service, all talking over the Zenoh router.
#
#   docker compose up --build --abort-on-container-exit --exit-code-from env
#
# runs one mission (the env service exits when its episodes are done; the flags stop the rest then).
# DREUS_MISSION (default m1) names the mission: `DREUS_MISSION=m2 docker compose up ...`.
#
# No Docker engine runs on the project's build machines: there this file is validated, not run
# (`make compose-check`: compose-go's `config --quiet` and check-jsonschema's compose-spec schema;
# tests/test_compose.py also checks every command against the real `dreus` argument parser).
# The swarm database (db) serves its REST API on http://localhost:8080 (OpenAPI at /docs); it needs
# API tokens and refuses to start without them (`dreus db token` makes one):
#
#   DREUS_DB_TOKENS="ops:admin:$(dreus db token),team:reader:$(dreus db token)" docker compose up ...
#
# Perception: the env renders every UAV's camera; perception (the queue manager) hands the frames to
# the stage workers and sends the sightings to the db through its outbox. `detector` may be scaled
# (`docker compose up --scale detector=2`): its `--replica auto` gives each replica its own number (from its host name).
#
# UAVs: the small preset flies 10 UAVs, split over two processes, uav-a (ids 0-4) and uav-b (ids
# 5-9). Every UAV process needs its own id range, so they are separate services, not replicas of one
# (do not `--scale` them: two replicas would fly the same ids). To fly more UAVs, copy a uav
# service as uav-c with `--ids 10-14` (and its healthcheck's `uav 10-14`), add `--uavs 15` to the env
# and to every uav command, and add uav-c to env's depends_on.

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
  init: true
  stop_grace_period: 20s

# A UAV process: waits for the router and the aggregator (whose global model it starts rounds from).
x-uav: &uav
  <<: *dreus
  environment: *client-env
  restart: on-failure
  depends_on:
    router:
      condition: service_healthy
    aggregator:
      condition: service_healthy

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

  uav-a:
    <<: *uav
    command: ["uav", "--ids", "0-4", "--scenario", "small", "--k", "6",
              "--checkpoint", "deploy/models/small-fedavg.pt"]
    healthcheck:
      test: ["CMD", "python", "-c", *probe, "uav", "0-4"]
      interval: 10s
      timeout: 10s
      retries: 6
      start_period: 60s

  uav-b:
    <<: *uav
    command: ["uav", "--ids", "5-9", "--scenario", "small", "--k", "6",
              "--checkpoint", "deploy/models/small-fedavg.pt"]
    healthcheck:
      test: ["CMD", "python", "-c", *probe, "uav", "5-9"]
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
      uav-a:
        condition: service_healthy
      uav-b:
        condition: service_healthy

volumes:
  # Runs volume: the aggregator's state (/data/aggregator.pt), the database file and the outboxes.
  dreus-data:
