# syntax=docker/dockerfile:1
# One image for every EXO-UL8 service: the command picks the service (exo-sensor-io, exo-estimator,
# exo-reference, exo-mirror, exo-recorder, or the operator CLI `exo`). Build from the repository root:
#     docker build -f deploy/Dockerfile -t exo-ul8:dev .
# (deploy/compose.yaml does the same; the root .dockerignore keeps the context to what is copied
# here, with BuildKit and the legacy builder alike.) docs/deploy.md, section 4.
#
# Reproducible: the base image by digest (refresh: `docker buildx imagetools inspect
# python:3.11-slim-bookworm`), every Python package by version and sha256 (deploy/requirements.lock,
# pip --require-hashes, wheels only), the project built with the locked setuptools and no index
# (--no-build-isolation --no-index), the Debian packages by exact version. What the build still
# fetches: the digest-pinned base, the three pinned Debian packages (apt), the locked wheels (PyPI).
ARG BASE_IMAGE=python:3.11-slim-bookworm@sha256:2333bd330d12de02514770b3585cad313644316047cdee24a7acfdece6de6efb
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib

# tini as PID 1 (forwards SIGTERM/SIGINT to Python, reaps children); the native libraries the wheels
# link but do not ship: libgomp1 (OpenMP, pin/coal), libquadmath0 (cmeel-boost). The list is
# checked against `ldd` of every extension module by tests/deploy/test_image.py.
# Exact bookworm (amd64) versions: the image gets these or the build fails ("Version ... was not
# found", e.g. after a Debian point release replaced one; refresh with `apt-cache policy tini libgomp1
# libquadmath0` in the base image, docs/deploy.md section 4). Their dependencies are fixed by them
# and the base: libgomp1 and libquadmath0 need gcc-12-base of exactly their version, libc6 is the
# base's. tests/deploy/test_image.py fails on an unpinned package.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        tini=0.19.0-1+b3 libgomp1=12.2.0-14+deb12u1 libquadmath0=12.2.0-14+deb12u1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/exo

# Exact versions and hashes of every dependency and of the build backend (deploy/make_lock.py).
COPY deploy/requirements.lock ./requirements.lock
RUN pip install --require-hashes --no-deps --only-binary=:all: -r requirements.lock && pip check

# The project itself, from pyproject (its console scripts land in /usr/local/bin), built offline.
COPY pyproject.toml README.md ./
COPY exo_ul8 ./exo_ul8
COPY exo_runtime ./exo_runtime
COPY exo_analysis ./exo_analysis
COPY exo_sim ./exo_sim
COPY services ./services
RUN pip install --no-deps --no-build-isolation --no-index . && pip check

# Every entry point and every module imported: a missing native library fails here, not at start.
COPY deploy/check_image.py ./check_image.py
RUN python -I check_image.py exo-ul8 && exo --help > /dev/null

# An unprivileged user; /trials is the recorder's volume (a named volume inherits this owner).
RUN groupadd --system --gid 10001 exo \
    && useradd --system --uid 10001 --gid exo --home-dir /home/exo --create-home --shell /usr/sbin/nologin exo \
    && install -d -o exo -g exo /trials
USER 10001:10001
WORKDIR /home/exo

STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["exo", "--help"]
