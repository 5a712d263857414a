# aif-pong in containers: a zenohd router and one container per service.
#   docker compose -f docker/compose.yaml up --build
# Watch from the host:  aifpong monitor --connect tcp/127.0.0.1:7447
# (AIFPONG_PORT=N publishes the router on host port N instead.) Where eclipse/zenoh cannot
# be pulled, the router runs from our own image: add -f docker/compose.router.yaml.
# scripts/docker-check.sh builds, runs, checks and tears down all of it (docs/usage.md).
# The player is the whole active inference hierarchy: levels 1+2 (sensory: where to look,
# how the eye gets there) feed level 3 (proprio: the paddle), steered by level 4 (intero).
# Levels 1+2 read the vision model the host trained (`aifpong vision train` writes
# .cache/vision_model.npz, mounted read-only below). Level 3 alone on the true ball:
#   AIFPONG_EVIDENCE=oracle docker compose -f docker/compose.yaml up physics proprio
# A baseline plays instead (stop proprio first: one agent commands the paddle):
#   docker compose -f docker/compose.yaml --profile baseline up baseline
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

# Healthy while the service's liveliness token is on the router: `aifpong alive` asks the
# router, so a service that hangs up, crashes or cannot reach it turns unhealthy. Every
# check is a Python start (about 0.2 s of CPU), hence the long interval once started.
x-health: &health
  interval: 30s
  timeout: 10s
  retries: 3
  start_period: 60s
  start_interval: 2s

services:
  router:
    # Keep the tag in step with eclipse-zenoh in pyproject.toml (same protocol version).
    # No health check: the image (zenohd on Alpine) has no zenoh client to ask with. A
    # service that starts before it listens exits and is restarted.
    image: eclipse/zenoh:1.10.2
    command: ["--config", "/etc/zenoh/router.json5"]
    volumes:
      - ../configs/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "${AIFPONG_PORT:-7447}:7447/tcp"
    restart: unless-stopped
    init: true

  physics:
    <<: *service
    command: ["run", "physics", "--connect", "tcp/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "aifpong", "alive", "physics", "--connect", "tcp/router:7447"]

  camera:
    <<: *service
    command: ["run", "camera", "--connect", "tcp/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "aifpong", "alive", "camera", "--connect", "tcp/router:7447"]

  proprio:
    <<: *service
    # fovea (level 2's sightings) or oracle (the true ball from physics/state).
    command: ["--set", "proprio.evidence='${AIFPONG_EVIDENCE:-fovea}'", "run", "proprio", "--connect", "tcp/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "aifpong", "alive", "proprio", "--connect", "tcp/router:7447"]

  sensory:
    <<: *service
    command: ["run", "sensory", "--connect", "tcp/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "aifpong", "alive", "sensory", "--connect", "tcp/router:7447"]
    volumes:
      - ../.cache:/app/.cache:ro

  intero:
    <<: *service
    # Level 4: the paddle's target by expected free energy, sent down to level 3.
    command: ["run", "intero", "--connect", "tcp/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "aifpong", "alive", "intero", "--connect", "tcp/router:7447"]

  baseline:
    <<: *service
    command: ["run", "baseline", "--connect", "tcp/router:7447"]
    healthcheck:
      <<: *health
      test: ["CMD", "aifpong", "alive", "baseline", "--connect", "tcp/router:7447"]
    profiles: ["baseline"]
