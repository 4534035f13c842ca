# dcrl across containers: a zenohd router, the curriculum, the learner and scalable actors, all clients of the router.
#   docker compose up --scale actor=4
# The run folder (metrics.csv, TensorBoard events, checkpoints) lands in ./runs/compose on the host.
# The eclipse/zenoh image is pinned to the eclipse-zenoh version in pyproject.toml (1.10.2): keep them equal.

x-dcrl: &dcrl
  build: .
  image: dcrl:0.1.0
  depends_on: [zenohd]
  restart: on-failure

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    # The image's entrypoint is /zenohd: only its arguments here.
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
    ports: ["7447:7447"]

  curriculum:
    <<: *dcrl
    command: ["curriculum", "--env", "FetchPush-v4", "--seed", "0", "--run", "compose",
              "--mode", "client", "--connect", "tcp/zenohd:7447"]

  learner:
    <<: *dcrl
    command: ["learner", "--env", "FetchPush-v4", "--seed", "0", "--run", "compose",
              "--mode", "client", "--connect", "tcp/zenohd:7447", "--run-dir", "/runs/compose"]
    volumes: ["./runs:/runs"]

  actor:
    <<: *dcrl
    # One rollout process per container; `--scale actor=N` adds more. Without --first-id each picks a random id,
    # which also seeds it differently.
    command: ["actor", "--n", "1", "--env", "FetchPush-v4", "--seed", "0", "--run", "compose",
              "--mode", "client", "--connect", "tcp/zenohd:7447"]
    deploy:
      replicas: 2
