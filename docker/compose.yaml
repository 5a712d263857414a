# aif-pong in containers: a zenohd router and one container per service.
#   docker compose -f docker/compose.yaml up --build
# Watch from the host:  aifpong monitor --connect tcp/127.0.0.1:7447
# The player is the active inference agent (proprio, by default with the oracle as its
# vision); a baseline plays instead with:
#   docker compose -f docker/compose.yaml --profile baseline up
# (then stop proprio: only one agent may command the paddle). The full vision loop, levels
# 1+2 (where to look, how the eye gets there) feeding level 3, runs with:
#   AIFPONG_EVIDENCE=fovea docker compose -f docker/compose.yaml --profile vision up
# Levels 1+2 read the vision model the host trained (`aifpong vision train` writes
# .cache/vision_model.npz, mounted read-only below).
name: aifpong

x-service: &service
  image: aifpong:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  environment:
    MUJOCO_GL: egl
  depends_on:
    - router
  restart: unless-stopped
  init: true

services:
  router:
    # Keep the tag in step with eclipse-zenoh in pyproject.toml (same protocol version).
    image: eclipse/zenoh:1.10.2
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ../configs/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447/tcp"
    restart: unless-stopped
    init: true

  physics:
    <<: *service
    command: ["run", "physics", "--connect", "tcp/router:7447"]

  camera:
    <<: *service
    command: ["run", "camera", "--connect", "tcp/router:7447"]

  proprio:
    <<: *service
    # oracle (the true ball from physics/state) or fovea (level 2's sightings).
    command: ["--set", "proprio.evidence='${AIFPONG_EVIDENCE:-oracle}'", "run", "proprio", "--connect", "tcp/router:7447"]

  sensory:
    <<: *service
    command: ["run", "sensory", "--connect", "tcp/router:7447"]
    volumes:
      - ../.cache:/app/.cache:ro
    profiles: ["vision"]

  intero:
    <<: *service
    # Level 4 (the paddle's target by expected free energy) over level 3; add it with
    #   docker compose -f docker/compose.yaml --profile intero up
    command: ["run", "intero", "--connect", "tcp/router:7447"]
    profiles: ["intero"]

  baseline:
    <<: *service
    command: ["run", "baseline", "--connect", "tcp/router:7447"]
    profiles: ["baseline"]
