# One image for every aif-pong service (and, where no zenohd image is at hand, the router):
#   docker run aifpong run physics --connect ...
# Build from the repository root with BuildKit (the default of Docker 23 and later, and of
# `docker compose`; DOCKER_BUILDKIT=1 for older clients):
#   docker build -f docker/Dockerfile -t aifpong .
# BASE is any Debian-based image with Python 3.11 (python3 and its venv module). The
# default is the official one; scripts/docker-check.sh gives one made from Debian's own
# packages (docker/base.sh) where no registry image can be pulled.
# A TLS-intercepting proxy's CA for pip goes in as a secret, never into a layer:
#   docker build --secret id=ca_bundle,src=/etc/ssl/certs/ca-certificates.crt ...
ARG BASE=python:3.11-slim
FROM ${BASE}

# Mesa's EGL and software rasteriser: MuJoCo renders headless on the CPU (the camera).
# Keep this list in step with .ci/run.
ARG DEBIAN_FRONTEND=noninteractive
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libglx-mesa0 libopengl0 \
    && rm -rf /var/lib/apt/lists/*

# A venv of its own: the same steps on the official image (Python in /usr/local) and on a
# Debian one (whose system Python refuses `pip install`, PEP 668).
ENV VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/venv

WORKDIR /app
# The dependencies first, from pyproject.toml alone, so a change of the sources reuses
# this layer (the download is most of the build).
COPY pyproject.toml docker/requirements.py ./
RUN --mount=type=secret,id=ca_bundle \
    if [ -s /run/secrets/ca_bundle ]; then export PIP_CERT=/run/secrets/ca_bundle; fi \
    && python3 requirements.py > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    && rm requirements.py /tmp/requirements.txt
COPY README.md ./
COPY aifpong ./aifpong
COPY shared ./shared
COPY services ./services
COPY configs ./configs
# Editable, so the package keeps finding configs/default.toml beside shared/ (the config
# loader looks for it there, and a plain wheel does not carry configs/). No build isolation:
# the build backend is in the venv already, so nothing more is downloaded here.
RUN pip install --no-build-isolation --no-deps -e .
# Byte-code made now: /app is read-only to the services, so no run would cache it, and
# every start (each health check's `aifpong alive` too) would compile the sources again.
# Likewise the numba kernels (level 3's ball, the generalised filter's step, the retina's
# pyramid), compiled into a cache of their own that the services may read (numba takes a
# cache directory only where it could also write).
ENV NUMBA_CACHE_DIR=/opt/numba-cache
RUN python3 -m compileall -q aifpong shared services \
    && python3 -m services.proprio.ballistics \
    && python3 -m shared.vision.wavelets \
    && python3 -m shared.aif.gf_kernels \
    && chmod -R a+rwX /opt/numba-cache

# Services run as an unprivileged user; nothing in /app needs to be written at run time.
RUN useradd --create-home --uid 1000 pong
USER pong

ENTRYPOINT ["aifpong"]
CMD ["--help"]
