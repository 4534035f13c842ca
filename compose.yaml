# dcrl across containers: a zenohd router, the curriculum, the learner and scalable actors, all clients of the router.
# Secured (docs/security.md): mutual TLS, a password per role and access control on the router; the router listens
# on tls/0.0.0.0:7447 only. Make the secrets once, next to this file, then start:
#   dcrl secure init secrets --run compose --router tls/zenohd:7447 --files-at /run/secrets
#   docker compose up --scale actor=4
# Each container gets only its own key and password (the `secrets:` of each service); secrets/ca.key stays on the
# host. Actors on other machines dial the published port: add `--router tls/<this host's name>:7447` to the init
# so the router's certificate names it too. The dcrl containers run as the image's user dcrl (uid 1000): if you are
# not uid 1000, `sudo chown 1000 secrets/learner.* secrets/curriculum.* secrets/actor.*` so they can read theirs.
# The run folder (metrics.csv, TensorBoard events, checkpoints) lands in the named volume `runs`, at /runs/compose:
# docker creates it owned by the image's user, so the learner can write it on any host. Copy it out with
#   docker compose cp learner:/runs/compose ./runs/compose
# The task and the schedule: DCRL_ENV (default FetchPush-v4) and DCRL_PRESET (default paper), the same for every
# service, e.g. `DCRL_ENV=FetchReach-v4 DCRL_PRESET=single-worker docker compose up`.
# A host that cannot pull the eclipse/zenoh image runs `dcrl router` in its place with the same secured config:
#   docker compose -f compose.yaml -f compose.local.yaml up --scale actor=4
# scripts/compose-check.sh builds the image, runs all of it on one host and checks it (benchmarks/results/compose_check/).
# The eclipse/zenoh image is pinned to the eclipse-zenoh version in pyproject.toml (1.10.2): keep them equal.

x-dcrl: &dcrl
  build: .
  image: dcrl:0.1.0
  depends_on: [zenohd]
  restart: on-failure

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    # The image's entrypoint is /zenohd: only its arguments here. The config holds the TLS listener, the password
    # dictionary and the access control; the REST plugin stays off (it would answer anyone, unauthenticated).
    command: ["-c", "/run/secrets/router.json5", "--no-multicast-scouting", "--rest-http-port", "none"]
    ports: ["7447:7447"]
    secrets:
      - {source: ca_pem, target: ca.pem}
      - {source: router_pem, target: router.pem}
      - {source: router_key, target: router.key}
      - {source: router_json5, target: router.json5}
      - {source: passwords_txt, target: passwords.txt}

  curriculum:
    <<: *dcrl
    # --continue: a container restarted after a crash (restart: on-failure) resumes from the run's checkpoint.
    command: ["curriculum", "--env", "${DCRL_ENV:-FetchPush-v4}", "--preset", "${DCRL_PRESET:-paper}",
              "--seed", "0", "--run", "compose", "--zenoh-config", "/run/secrets/curriculum.json5",
              "--run-dir", "/runs/compose", "--continue"]
    volumes: ["runs:/runs"]
    secrets:
      - {source: ca_pem, target: ca.pem}
      - {source: curriculum_pem, target: curriculum.pem}
      - {source: curriculum_key, target: curriculum.key}
      - {source: curriculum_json5, target: curriculum.json5}

  learner:
    <<: *dcrl
    command: ["learner", "--env", "${DCRL_ENV:-FetchPush-v4}", "--preset", "${DCRL_PRESET:-paper}",
              "--seed", "0", "--run", "compose", "--zenoh-config", "/run/secrets/learner.json5",
              "--run-dir", "/runs/compose", "--continue"]
    volumes: ["runs:/runs"]
    secrets:
      - {source: ca_pem, target: ca.pem}
      - {source: learner_pem, target: learner.pem}
      - {source: learner_key, target: learner.key}
      - {source: learner_json5, target: learner.json5}

  actor:
    <<: *dcrl
    # One rollout process per container; `--scale actor=N` adds more. Without --first-id each picks a random id,
    # which also seeds it differently. Every actor has the one actor identity.
    command: ["actor", "--n", "1", "--env", "${DCRL_ENV:-FetchPush-v4}", "--preset", "${DCRL_PRESET:-paper}",
              "--seed", "0", "--run", "compose", "--zenoh-config", "/run/secrets/actor.json5"]
    deploy:
      replicas: 2
    secrets:
      - {source: ca_pem, target: ca.pem}
      - {source: actor_pem, target: actor.pem}
      - {source: actor_key, target: actor.key}
      - {source: actor_json5, target: actor.json5}

# The files the init command above writes; compose mounts each at /run/secrets/<target>.
secrets:
  ca_pem: {file: ./secrets/ca.pem}
  passwords_txt: {file: ./secrets/passwords.txt}
  router_pem: {file: ./secrets/router.pem}
  router_key: {file: ./secrets/router.key}
  router_json5: {file: ./secrets/router.json5}
  curriculum_pem: {file: ./secrets/curriculum.pem}
  curriculum_key: {file: ./secrets/curriculum.key}
  curriculum_json5: {file: ./secrets/curriculum.json5}
  learner_pem: {file: ./secrets/learner.pem}
  learner_key: {file: ./secrets/learner.key}
  learner_json5: {file: ./secrets/learner.json5}
  actor_pem: {file: ./secrets/actor.pem}
  actor_key: {file: ./secrets/actor.key}
  actor_json5: {file: ./secrets/actor.json5}

volumes:
  runs: {}
