# One image for every aif-pong service: `docker run aifpong run physics --connect ...`.
# Build from the repository root: docker build -f docker/Dockerfile -t aifpong .
FROM python:3.11-slim

# Mesa's EGL and software rasteriser: MuJoCo renders headless on the CPU (the camera).
# Keep this list in step with .ci/run.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libglx-mesa0 libopengl0 \
    && rm -rf /var/lib/apt/lists/*

ENV MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
COPY pyproject.toml ./
COPY README.md ./
COPY aifpong ./aifpong
COPY shared ./shared
COPY services ./services
COPY configs ./configs
# Editable, so the package keeps finding configs/default.toml beside shared/ (the config
# loader looks for it there, and a plain wheel does not carry configs/).
RUN pip install -e .
# Byte-code made now: /app is read-only to the services, so no run would cache it, and
# every start (each health check's `aifpong alive` too) would compile the sources again.
RUN python -m compileall -q aifpong shared services

# Services run as an unprivileged user; nothing in /app needs to be written at run time.
RUN useradd --create-home --uid 1000 pong
USER pong

ENTRYPOINT ["aifpong"]
CMD ["--help"]
