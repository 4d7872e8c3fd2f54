#!/usr/bin/env bash
# `make docker-base`: a local stand-in for python:3.11-slim, for machines that reach no image registry
# (the project's own: Debian's packages are reachable, Docker Hub is not). Debian bookworm's python3 is
# 3.11, like python:3.11-slim; the image is made from Debian's packages with debootstrap and imported.
# Build the project's image on it with `--build-arg BASE=dreus-base:bookworm` (make compose-up does).
# A no-op when the image exists already (FORCE=1 remakes it). Needs root (debootstrap, docker).
set -euo pipefail
name="${1:-dreus-base:bookworm}"
suite="${SUITE:-bookworm}"
mirror="${MIRROR:-http://deb.debian.org/debian}"
if [ -z "${FORCE:-}" ] && docker image inspect "$name" >/dev/null 2>&1; then
    echo "docker-base: $name exists (FORCE=1 to remake it)"
    exit 0
fi
command -v debootstrap >/dev/null || { echo "docker-base: debootstrap is not installed (apt-get install debootstrap)" >&2; exit 1; }
root="$(mktemp -d "${TMPDIR:-/var/tmp}/dreus-base.XXXXXX")"
trap 'rm -rf "$root"' EXIT
start=$(date +%s)
# python3 + venv + CA certificates, as python:3.11-slim has them; nothing else (the Dockerfile adds the rest)
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates "$suite" "$root" "$mirror" \
    > "$root.log" 2>&1 || { tail -20 "$root.log" >&2; rm -f "$root.log"; exit 1; }
rm -f "$root.log"
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
tar -C "$root" -c . | docker import \
    --change 'ENV LANG=C.UTF-8 PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["python3"]' - "$name" >/dev/null
echo "docker-base: $name made in $(( $(date +%s) - start )) s ($(docker image inspect -f '{{.Size}}' "$name" | awk '{printf "%.0f MB", $1/1e6}'))"
