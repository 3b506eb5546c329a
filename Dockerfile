# DrivePI Serve: the HTTP service with the embedded default model (tiny preset), CPU by default.
#
#   CPU:  docker build -t drivepi-serve:0.1.0 .
#   GPU:  docker build -t drivepi-serve:0.1.0-cu128 \
#           --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 .
#   Run:  docker run --rm -p 8000:8000 drivepi-serve:0.1.0
#         docker run --rm --gpus all -p 8000:8000 drivepi-serve:0.1.0-cu128 --dtype bfloat16
#
# Arguments after the image name are `drivepi serve` flags; every setting is also a DRIVEPI_* variable.
# The CUDA wheels of torch bring their own CUDA runtime, so the GPU image needs no CUDA base image: the
# host's driver is mounted in by the NVIDIA container toolkit. BASE_IMAGE may still name one (e.g.
# nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04) where a site requires it; Python is installed if absent.

ARG BASE_IMAGE=python:3.11-slim-bookworm

# ---------------------------------------------------------------------------------------------- base
# Both stages start here, so the virtual environment copied from `build` finds the same interpreter.
FROM ${BASE_IMAGE} AS base
# DL3008 (pin apt versions): the version is whatever the chosen BASE_IMAGE's distribution ships.
# hadolint ignore=DL3008
RUN if ! command -v python3 >/dev/null; then \
        apt-get update \
        && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3 python3-venv \
        && rm -rf /var/lib/apt/lists/*; \
    fi
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH

# --------------------------------------------------------------------------------------------- build
FROM base AS build
# torch alone from the PyTorch index (cpu or cuXXX); everything else from PyPI. The serve extra's
# torch==2.13.0 pin is then already satisfied by 2.13.0+cpu / 2.13.0+cu128.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0
RUN python3 -m venv /opt/venv \
    && pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"
WORKDIR /src
COPY pyproject.toml README.md ./
COPY clients clients
COPY model model
COPY service service
# A regular (not editable) install: the default model is package data of drivepi.model, so it lands
# in site-packages. Loading it here fails the build if the package data went missing.
# DL3013 (pin pip versions): the project itself; its dependency ranges live in pyproject.toml.
# hadolint ignore=DL3013
RUN pip install ".[serve]" \
    && python -c "from drivepi.model import load_default; print(load_default().config.preset)"

# ------------------------------------------------------------------------------------------- runtime
FROM base AS runtime
# A fixed numeric id, so Kubernetes' runAsNonRoot can check it without reading /etc/passwd.
RUN groupadd --system --gid 10001 drivepi \
    && useradd --system --uid 10001 --gid 10001 --no-create-home --shell /usr/sbin/nologin drivepi
COPY --from=build /opt/venv /opt/venv
# Listen on every interface inside the container; nothing is ever fetched from a model hub; the user
# has no home, and the root filesystem may be read-only: caches go to /tmp. The two MALLOC_ settings
# hand freed multi-MB tensor buffers back to the kernel: with glibc's defaults RSS crept 6 % in a
# 10-minute soak, with these it stays flat (docs/reliability.md).
ENV DRIVEPI_HOST=0.0.0.0 \
    DRIVEPI_PORT=8000 \
    HF_HUB_OFFLINE=1 \
    HOME=/tmp \
    HF_HOME=/tmp/huggingface \
    MALLOC_ARENA_MAX=2 \
    MALLOC_MMAP_THRESHOLD_=65536
USER 10001:10001
WORKDIR /tmp
EXPOSE 8000
# /livez, not /readyz: a replica that is loading or draining is alive and must not be restarted.
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request as u; u.urlopen('http://127.0.0.1:%s/livez' % os.environ.get('DRIVEPI_PORT', '8000'), timeout=4)"]
ENTRYPOINT ["drivepi", "serve"]
