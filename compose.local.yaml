# An override of compose.yaml for a host that cannot pull the eclipse/zenoh image (no Docker Hub): the router runs
# as `dcrl router` from the dcrl image instead, with the same secured config, so the same TLS listener
# (tls/0.0.0.0:7447), the same password dictionary and the same access control; only its image and command change.
#   docker compose -f compose.yaml -f compose.local.yaml up --scale actor=4
# The dcrl image runs as uid 1000: the router's files must be readable by it as well, so on top of compose.yaml's
#   sudo chown 1000 secrets/router.* secrets/passwords.txt
# dcrl router has no REST plugin, and multicast scouting stays off unless the config turns it on (it does not).
services:
  zenohd:
    build: .
    image: dcrl:0.1.0
    command: ["router", "--zenoh-config", "/run/secrets/router.json5"]
    restart: on-failure
