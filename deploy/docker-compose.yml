# A local bher cluster: a Zenoh router and the replay, the learner, K actors and the evaluator.
# Needs Docker Compose v2 (`docker compose`, v2.20 or later: the top-level `name:` and
# `attach:`); compose v1 (`docker-compose`) refuses this file.
#
#   cd deploy && docker compose up --build --scale actor=8
#
# returns by itself at the end of the run: with status 0 once the learner has finished its
# epochs and the evaluator has evaluated them (the `end` service waits for both), non-zero when the learner failed (it gave up after
# its restarts, or never started). The router is not attached (`attach: false`): the command
# returns without it; `docker compose down` removes it with the rest (the bher router of
# docker-compose.bher-router.yml leaves by itself). For a long run in the background:
#
#   docker compose up -d --build --scale actor=8 --scale end=0 && docker compose logs -f
#
# (`--scale end=0`: `up -d` would otherwise wait for the run to finish before returning).
#
# Variables come from .env (the environment name, K, epochs, run name); the shell overrides
# them. The image is built once, by the learner service (the others use it as it is), with the
# build arguments TORCH_INDEX_URL and TORCH_FIND_LINKS and the build network
# BHER_BUILD_NETWORK from the shell (see README.md). Every client connects to the router by its
# service name: multicast scouting does not cross the Docker bridge. Each actor replica plays
# head (replica index - 1) mod K (BHER_HEAD=replica; see README.md). The `runs` volume holds the
# run directory /runs/<run>: the learner's rows (learner.csv) and checkpoint.pt, the
# evaluator's results (evaluations.csv), their join metrics.csv, TensorBoard events, and the
# replay's episode log and checkpoints (replay/); a restarted learner (--resume) or replay
# continues from there. tests/test_deploy.py starts every command below as written, so this
# file cannot drift from the CLI; tests/test_docker_cluster.py runs it with Docker.
name: bher

x-bher: &bher
  image: bher:latest
  # built once, by the learner service below: never pulled (bher:latest is no registry's)
  pull_policy: never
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
      - "${BHER_ROUTER_PORT:-7447}:7447"
    restart: unless-stopped
    # `docker compose up` returns when the run is over without waiting for the router
    attach: false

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
    # the one service that builds bher:latest: when it is missing, or with --build; never
    # pulled (pull_policy: never, from x-bher)
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      network: ${BHER_BUILD_NETWORK:-default}
      args:
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
        TORCH_FIND_LINKS: ${TORCH_FIND_LINKS:-}
    # a learner that has failed four times (the engine counts over the whole run) is given up,
    # and `up` returns its status
    restart: on-failure:3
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
      - --n-test-rollouts
      - ${BHER_TEST_ROLLOUTS}
      # its results go beside the learner's rows, joined there into metrics.csv
      - --out
      - /runs/${BHER_RUN}
    volumes:
      - runs:/runs

  # the end of the run, for `docker compose up`: it starts once the learner has exited with
  # status 0 (its epochs done) and the evaluator after it (the epochs it still held played)
  # and says so; a learner that failed makes `up` return non-zero
  end:
    image: bher:latest
    pull_policy: never
    network_mode: none
    restart: "no"
    deploy:
      replicas: 1
    depends_on:
      learner:
        condition: service_completed_successfully
      evaluator:
        condition: service_completed_successfully
    command: ["python", "-c", "print('bher: the epochs are trained and evaluated; the run is over')"]

volumes:
  runs:
