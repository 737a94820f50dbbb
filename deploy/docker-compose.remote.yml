# Actors on a second machine, clients of the first machine's router (its port 7447):
#
#   # machine A (router, replay, learner, evaluator, and actors for heads 0-3)
#   docker compose up -d --build router replay learner evaluator
#   docker compose up -d --no-deps --scale actor=4 actor
#   # machine B (actors for heads 4-7)
#   BHER_ROUTER_ADDRESS=<A's address> BHER_HEAD=replica+4 docker compose \
#     -f docker-compose.yml -f docker-compose.remote.yml up -d --build --no-deps --scale actor=4 actor
#
# The name `router` resolves to machine A inside the actor containers, so their command stays
# `--connect tcp/router:7447` (and, with docker-compose.secure.yml added as well, the TLS
# certificate's name `router` still matches). On B the actor service builds the image (on A
# the learner does).
services:
  actor:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      network: ${BHER_BUILD_NETWORK:-default}
      args:
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
        TORCH_FIND_LINKS: ${TORCH_FIND_LINKS:-}
    extra_hosts:
      - "router:${BHER_ROUTER_ADDRESS:?set BHER_ROUTER_ADDRESS to the first machine's address}"
    environment:
      BHER_HEAD: ${BHER_HEAD:-replica}
