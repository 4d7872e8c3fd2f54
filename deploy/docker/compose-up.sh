#!/usr/bin/env bash
# `make compose-up`: the swarm in containers on this machine, from the repository's docker-compose.yml.
# 1. a Docker engine and the compose plugin (deploy/docker/engine.sh);
# 2. the API tokens of the database, made once into $COMPOSE_ENV (mode 600; `make compose-down` reads it);
# 3. the base image: $DREUS_BASE if set, else python:3.11-slim if it is here or can be pulled, else a
#    local one from Debian's packages (`make docker-base`: debootstrap + docker import);
# 4. `docker compose up -d --build --wait`: builds the image, starts every service and waits on the
#    healthchecks; then prints the REST URL and where the tokens are.
set -euo pipefail
cd "$(dirname "$0")/../.."
env_file="${COMPOSE_ENV:-runs/compose/compose.env}"
bash deploy/docker/engine.sh
if [ ! -s "$env_file" ]; then
    mkdir -p "$(dirname "$env_file")"
    ( umask 077
      echo "DREUS_DB_TOKENS=ops:admin:$(.venv/bin/dreus db token),team:reader:$(.venv/bin/dreus db token)" > "$env_file" )
    echo "compose-up: API tokens made: $env_file"
fi
if [ -z "${DREUS_BASE:-}" ]; then
    if docker image inspect python:3.11-slim >/dev/null 2>&1 || timeout 120 docker pull -q python:3.11-slim >/dev/null 2>&1; then
        export DREUS_BASE=python:3.11-slim
    else
        echo "compose-up: python:3.11-slim cannot be pulled here: building on a local Debian base (make docker-base)"
        bash deploy/docker/base.sh dreus-base:bookworm
        export DREUS_BASE=dreus-base:bookworm
    fi
fi
start=$(date +%s)
docker compose --env-file "$env_file" up -d --build --wait --wait-timeout "${WAIT_S:-900}"
port="$(docker compose --env-file "$env_file" port db 8080 | sed 's/.*://')"
cat <<MSG
compose-up: the swarm is up in $(( $(date +%s) - start )) s (image FROM $DREUS_BASE); the mission runs now.
  REST API      http://localhost:${port:-8080}  (OpenAPI at /docs, survivors at /survivors, readiness at /readyz)
  API tokens    $env_file  (DREUS_DB_TOKENS=name:role:token,...; send one as 'Authorization: Bearer TOKEN')
  follow it     docker compose --env-file $env_file logs -f env
  stop it       make compose-down  (removes its containers, network and volume)
MSG
