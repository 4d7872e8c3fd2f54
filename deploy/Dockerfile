# The DREUS image: one image for every process of the swarm. The compose service's `command` picks
# the process (`dreus router | aggregator | env | uav ...`). Built from the repository root by
# `docker compose build` (docker-compose.yml: build context `.`, dockerfile deploy/Dockerfile).
# No Docker engine runs on the project's build machines: this file is written for a machine that has
# one and is not built there (`make compose-check` validates the compose file only).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# Pinned requirements first, in their own layers, so that a code change does not reinstall them.
# - torch and torchvision come from PyTorch's CPU index (2.14.1+cpu and 0.29.1+cpu, no CUDA
#   libraries: about 200 MB instead of several GB); the lock's `torch==2.14.1` then counts as
#   satisfied (PEP 440 ignores the local label `+cpu`), so the rest comes from PyPI at the pins.
#   The lock's nvidia-*, cuda-* and triton pins belong to the CUDA build the project's machines
#   install from their disk; they are left out here.
# - Only the runtime part of requirements.lock is installed: everything from its `# dev` line on
#   (pytest, ruff, grpcio-tools, compose-go, check-jsonschema, ...) stays out of the image.
# - opencv stays out: no pin starting with `opencv` is ever installed here (the perception chain
#   brings its own image with its issue).
COPY requirements.lock ./
RUN pip install --no-deps --index-url https://download.pytorch.org/whl/cpu \
        "$(grep -E '^torch==' requirements.lock)" "$(grep -E '^torchvision==' requirements.lock)" \
 && sed '/^# dev/,$d' requirements.lock | grep -viE '^(opencv|nvidia-|cuda-|triton)' > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt \
 && rm /tmp/requirements.txt

# The project itself (editable, as `make install` does; setuptools comes pinned from the lock).
COPY pyproject.toml README.md LICENSE ./
COPY proto ./proto
COPY services ./services
COPY deploy ./deploy
RUN pip install --no-deps --no-build-isolation -e . \
 && useradd --create-home --uid 10001 --user-group dreus \
 && mkdir -p /data \
 && chown dreus:dreus /data

# Runs volume: the aggregator's state (and, with its issue, the swarm database file). A named
# volume mounted here starts with this directory's owner, so the non-root user can write it.
VOLUME ["/data"]
USER dreus

# The router's Zenoh endpoint (only the router service listens).
EXPOSE 7447

ENTRYPOINT ["dreus"]
CMD ["--help"]
