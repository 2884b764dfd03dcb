# syntax=docker/dockerfile:1
#
# Image of the grasp service: CPU only, onnxruntime + Open3D, no torch.
#
# Build from the repository root (the build context must be the repo, not docker/):
#   docker build -f docker/Dockerfile -t suction-grasp:0.1.0 .
# Run (recorded answers and feedback in a named volume):
#   docker run --rm -p 127.0.0.1:8000:8000 --read-only --tmpfs /tmp \
#       -v suction-grasp-data:/var/lib/suction-grasp suction-grasp:0.1.0
#
# Two stages: `build` resolves and installs the `service` extra into a virtual
# environment; `runtime` gets that environment, the few shared libraries Open3D's
# wheel links against, and nothing else (no pip cache, no build tools, no sources).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --------------------------------------------------------------------------- build
FROM ${PYTHON_IMAGE} AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

# A C++ compiler for the one runtime dependency published without a manylinux wheel
# (fpsample, the fast farthest-point sampler); it stays in this stage only.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends g++ \
 && rm -rf /var/lib/apt/lists/*

RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /src
# Only what the runtime package needs: the service, the client SDK (it owns the
# `suction-grasp` console script) and the packaging metadata. The trainer
# (model_export) and its torch dependency stay out of the image.
COPY pyproject.toml README.md ./
COPY docker/constraints.txt ./docker/constraints.txt
COPY clients ./clients
COPY service ./service

# A regular (non-editable) install, so the venv is self-contained and the bundled
# model files travel as package data. `.[service]` is the runtime extra: no torch.
# The constraints pin the whole closure to the versions the tests ran against
# (regenerate with docker/pin_constraints.py when pyproject.toml changes).
RUN pip install --no-cache-dir --constraint docker/constraints.txt ".[service]" \
 && python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)"

# --------------------------------------------------------------------------- runtime
FROM ${PYTHON_IMAGE} AS runtime

LABEL org.opencontainers.image.title="suction-grasp" \
      org.opencontainers.image.description="HTTP service that answers ranked suction grasps from a depth image" \
      org.opencontainers.image.licenses="Apache-2.0"

# Shared libraries the Open3D (open3d-cpu) wheel links against that python:slim lacks:
# libusb-1.0 and libudev (its RealSense/Azure Kinect I/O), the GLVND libGL/libEGL and
# libX11 (its rendering module, linked even when unused), libgomp (OpenMP).
# Versions are left to the base image's Debian release on purpose: pinning exact
# Debian revisions breaks the build every time a security update supersedes them.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
        libegl1 \
        libgl1 \
        libgomp1 \
        libudev1 \
        libusb-1.0-0 \
        libx11-6 \
 && rm -rf /var/lib/apt/lists/*

# A fixed numeric uid/gid, so Kubernetes' runAsNonRoot can verify it. The data
# directory (feedback database, recorded frames) belongs to it, so a named volume
# mounted there starts writable by the service.
RUN groupadd --system --gid 10001 grasp \
 && useradd --system --uid 10001 --gid grasp --no-create-home \
        --home-dir /nonexistent --shell /usr/sbin/nologin grasp \
 && mkdir -p /var/lib/suction-grasp \
 && chown 10001:10001 /var/lib/suction-grasp

COPY --from=build /opt/venv /opt/venv

# The root filesystem may be mounted read-only: no bytecode writes, HOME and
# temporary files under /tmp (a tmpfs / emptyDir in compose and Kubernetes). The
# compiled loops (numba) are compiled at start-up, during the predictor's warm-up,
# into numba's cache under HOME (the installed sources are not writable).
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    HOME=/tmp \
    TMPDIR=/tmp \
    SUCTION_GRASP_DATA_DIR=/var/lib/suction-grasp \
    HEALTHCHECK_PORT=8000

WORKDIR /tmp
USER 10001:10001
EXPOSE 8000

# Liveness of the process (readiness, i.e. a verified model, is /readyz, probed by
# the orchestrator). python:slim has no curl; the standard library does the probe.
# Serving on another port (CMD's --port)? Set HEALTHCHECK_PORT to the same number.
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; url = 'http://127.0.0.1:%s/healthz' % os.environ.get('HEALTHCHECK_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(url, timeout=4).status == 200 else 1)"]

# uvicorn finishes in-flight requests on SIGTERM before it exits.
STOPSIGNAL SIGTERM
# The service's own command line (`suction-grasp serve` without the client CLI around
# it, whose training plugins are not in this image). Settings: SUCTION_GRASP_* variables.
ENTRYPOINT ["python", "-m", "service.cli"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
