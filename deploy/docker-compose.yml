# A local bher cluster: a Zenoh router and the replay, the learner, K actors and the evaluator.
#
#   cd deploy && docker compose up --build --scale actor=8
#
# Variables come from .env (the environment name, K, epochs, run name); the shell overrides
# them. Every client connects to the router by its service name: multicast scouting does not
# cross the Docker bridge. Each actor replica plays head (replica index - 1) mod K
# (BHER_HEAD=replica; see README.md). The `runs` volume holds the run directory /runs/<run>:
# the learner's metrics.csv, checkpoint.pt and TensorBoard events, the replay's episode log and
# checkpoints (replay/); a restarted learner (--resume) or replay continues from there.
# tests/test_deploy.py starts every command below as written, so this file cannot drift from
# the CLI.
name: bher

x-bher: &bher
  image: bher:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  init: true
  restart: on-failure
  stop_grace_period: 30s
  depends_on:
    - router

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5", "--cfg=connect/endpoints:${BHER_PEER_ROUTERS:-[]}"]
    volumes:
      - ./router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"
    restart: unless-stopped

  replay:
    <<: *bher
    command:
      - bher-replay
      - --connect
      - tcp/router:7447
      - --no-multicast
      - --run
      - ${BHER_RUN}
      - --env
      - ${BHER_ENV}
      - --agent.heads
      - ${BHER_HEADS}
      - --data-dir
      - /runs/${BHER_RUN}/replay
    volumes:
      - runs:/runs

  learner:
    <<: *bher
    command:
      - bher-learner
      - --connect
      - tcp/router:7447
      - --no-multicast
      - --run
      - ${BHER_RUN}
      - --env
      - ${BHER_ENV}
      - --agent.heads
      - ${BHER_HEADS}
      - --epochs
      - ${BHER_EPOCHS}
      - --out
      - /runs/${BHER_RUN}
      - --resume
    volumes:
      - runs:/runs

  actor:
    <<: *bher
    environment:
      BHER_HEAD: replica
    command:
      - bher-actor
      - --connect
      - tcp/router:7447
      - --no-multicast
      - --run
      - ${BHER_RUN}
      - --env
      - ${BHER_ENV}
      - --agent.heads
      - ${BHER_HEADS}
    deploy:
      replicas: ${BHER_HEADS}

  evaluator:
    <<: *bher
    command:
      - bher-actor
      - --eval
      - --connect
      - tcp/router:7447
      - --no-multicast
      - --run
      - ${BHER_RUN}
      - --env
      - ${BHER_ENV}
      - --agent.heads
      - ${BHER_HEADS}

volumes:
  runs:
