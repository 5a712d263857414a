# The router from the aifpong image (`aifpong router`) instead of zenohd's, for a host that
# cannot pull eclipse/zenoh (scripts/docker-check.sh runs the stack so). Laid over the main
# file, it keeps the service's name (the others connect to tcp/router:7447), its port and
# its mounted configs/zenoh/router.json5, which `aifpong router` reads through
# bus.router_config:
#   docker compose -f docker/compose.yaml -f docker/compose.router.yaml up
services:
  router:
    image: aifpong:latest
    command:
      - "--set"
      - "bus.router_config='/etc/zenoh/router.json5'"
      - "router"
      - "--listen"
      - "tcp/0.0.0.0:7447"
