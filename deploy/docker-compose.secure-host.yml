# An actor host's own secured router (router-host-secure.json5), joined to the first machine's
# secured router, and the host's actors as its clients. Laid over docker-compose.yml and
# docker-compose.secure.yml on machine B, whose deploy/certs/ is its bundle from A's
# `gen-certs.sh --host B certs <B's address>` (certs/hosts/B/ on A):
#
#   BHER_PEER_ROUTERS='["tls/<A's address>:7447"]' BHER_HEAD=replica docker compose \
#     --env-file .env --env-file certs/secure.env -f docker-compose.yml \
#     -f docker-compose.secure.yml -f docker-compose.secure-host.yml \
#     up -d --build --scale actor=4 router actor
#
# The router is eclipse/zenoh's zenohd (the command is zenohd's; bher-router takes the same
# arguments: tests/test_secure_hosts.py runs it so). The actors' commands are those of
# docker-compose.secure.yml: tls/router:7447 is B's router, whose certificate names `router`,
# and BHER_PASSWORD_ACTOR is B's own actor password. On B the actor service builds the image.
services:
  router:
    volumes:
      - ./router-host-secure.json5:/etc/zenoh/router.json5:ro
      - ./certs/ca.pem:/etc/zenoh/certs/ca.pem:ro
    command:
      - -c
      - /etc/zenoh/router.json5
      - --cfg=connect/endpoints:${BHER_PEER_ROUTERS:?set BHER_PEER_ROUTERS to '["tls/<A's address>:7447"]'}
      - --cfg=transport/auth/usrpwd/password:"${BHER_PASSWORD_HOST:?pass --env-file certs/secure.env (B's bundle)}"

  actor:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      network: ${BHER_BUILD_NETWORK:-default}
      args:
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
        TORCH_FIND_LINKS: ${TORCH_FIND_LINKS:-}
    environment:
      BHER_HEAD: ${BHER_HEAD:-replica}
