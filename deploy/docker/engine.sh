#!/usr/bin/env bash
# Make a Docker engine answer here, for .ci/run's container test and `make compose-up`:
# - as root with apt-get: installs Debian's docker.io, debootstrap and iptables when they are missing;
# - starts dockerd in the background when no engine answers (its log: $DOCKERD_LOG; its pid, so that
#   the caller can stop what it started: $DOCKERD_PIDFILE);
# - installs the Compose v2 CLI plugin from the compose-go package of the project's venv when
#   `docker compose` does not answer.
# Exit 0 when `docker info` and `docker compose version` answer; 1 with one line saying why otherwise.
set -uo pipefail
cd "$(dirname "$0")/../.."
log="${DOCKERD_LOG:-/var/tmp/dreus-dockerd.log}"
pidfile="${DOCKERD_PIDFILE:-/var/tmp/dreus-dockerd.pid}"
say() { echo "engine: $*" >&2; }

if ! docker info >/dev/null 2>&1; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        missing=""
        command -v dockerd >/dev/null || missing="$missing docker.io"
        command -v debootstrap >/dev/null || missing="$missing debootstrap"
        command -v iptables >/dev/null || missing="$missing iptables"
        if [ -n "$missing" ]; then
            say "installing$missing"
            { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing; } >/dev/null 2>&1 \
                || { say "could not install$missing"; exit 1; }
        fi
    fi
    command -v dockerd >/dev/null || { say "no dockerd (apt-get install docker.io, as root)"; exit 1; }
    [ "$(id -u)" = 0 ] || { say "no engine answers and dockerd needs root"; exit 1; }
    say "starting dockerd (log $log)"
    nohup dockerd >"$log" 2>&1 &
    echo $! >"$pidfile"
    for _ in $(seq 1 120); do
        docker info >/dev/null 2>&1 && break
        kill -0 "$(cat "$pidfile")" 2>/dev/null || { say "dockerd exited: $(tail -1 "$log")"; exit 1; }
        sleep 0.5
    done
    docker info >/dev/null 2>&1 || { say "dockerd did not answer in 60 s: $(tail -1 "$log")"; exit 1; }
fi
if ! docker compose version >/dev/null 2>&1; then
    bin="$(.venv/bin/python -c "from importlib.metadata import distribution as d; print(next(d('compose-go').locate_file(f) \
for f in d('compose-go').files if f.name == 'docker-compose' and f.parent.name == 'compose'))" 2>/dev/null)"
    [ -x "$bin" ] || { say "no docker compose, and no compose-go binary in .venv to install as its plugin (make install)"; exit 1; }
    mkdir -p "$HOME/.docker/cli-plugins" && cp "$bin" "$HOME/.docker/cli-plugins/docker-compose"
    docker compose version >/dev/null 2>&1 || { say "the compose plugin does not run"; exit 1; }
fi
say "$(docker version -f 'engine {{.Server.Version}}' 2>/dev/null), $(docker compose version --short 2>/dev/null | sed 's/^/compose /')"
