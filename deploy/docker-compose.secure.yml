# The cluster behind the secured router (router-secure.json5): TLS, a user and password per
# role, access control. Laid over docker-compose.yml:
#
#   cd deploy && ./gen-certs.sh
#   docker compose --env-file .env --env-file certs/secure.env \
#     -f docker-compose.yml -f docker-compose.secure.yml up --build --scale actor=8
#
# The commands are those of docker-compose.yml with tls/ for tcp/ and the client TLS
# configuration (tests/test_deploy.py checks that they stay so; tests/test_secure_router.py
# runs them).
x-tls: &tls
  volumes:
    - ./client-tls.json5:/etc/bher/client-tls.json5:ro
    - ./certs/ca.pem:/etc/bher/certs/ca.pem:ro

services:
  router:
    volumes:
      - ./router-secure.json5:/etc/zenoh/router.json5:ro
      - ./certs/router.pem:/etc/zenoh/certs/router.pem:ro
      - ./certs/router.key:/etc/zenoh/certs/router.key:ro
      - ./certs/credentials.txt:/etc/zenoh/credentials.txt:ro

  replay:
    <<: *tls
    environment:
      BHER_ZENOH_USER: replay
      BHER_ZENOH_PASSWORD: ${BHER_PASSWORD_REPLAY:?run gen-certs.sh and pass --env-file certs/secure.env}
    command:
      - bher-replay
      - --connect
      - tls/router:7447
      - --zenoh-config
      - /etc/bher/client-tls.json5
      - --no-multicast
      - --run
      - ${BHER_RUN}
      - --env
      - ${BHER_ENV}
      - --agent.heads
      - ${BHER_HEADS}
      - --data-dir
      - /runs/${BHER_RUN}/replay

  learner:
    volumes:
      - runs:/runs
      - ./client-tls.json5:/etc/bher/client-tls.json5:ro
      - ./certs/ca.pem:/etc/bher/certs/ca.pem:ro
    environment:
      BHER_ZENOH_USER: learner
      BHER_ZENOH_PASSWORD: ${BHER_PASSWORD_LEARNER:?run gen-certs.sh and pass --env-file certs/secure.env}
    command:
      - bher-learner
      - --connect
      - tls/router:7447
      - --zenoh-config
      - /etc/bher/client-tls.json5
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

  actor:
    <<: *tls
    environment:
      BHER_HEAD: replica
      BHER_ZENOH_USER: actor
      BHER_ZENOH_PASSWORD: ${BHER_PASSWORD_ACTOR:?run gen-certs.sh and pass --env-file certs/secure.env}
    command:
      - bher-actor
      - --connect
      - tls/router:7447
      - --zenoh-config
      - /etc/bher/client-tls.json5
      - --no-multicast
      - --run
      - ${BHER_RUN}
      - --env
      - ${BHER_ENV}
      - --agent.heads
      - ${BHER_HEADS}

  evaluator:
    volumes:
      - runs:/runs
      - ./client-tls.json5:/etc/bher/client-tls.json5:ro
      - ./certs/ca.pem:/etc/bher/certs/ca.pem:ro
    environment:
      BHER_ZENOH_USER: evaluator
      BHER_ZENOH_PASSWORD: ${BHER_PASSWORD_EVALUATOR:?run gen-certs.sh and pass --env-file certs/secure.env}
    command:
      - bher-actor
      - --eval
      - --connect
      - tls/router:7447
      - --zenoh-config
      - /etc/bher/client-tls.json5
      - --no-multicast
      - --run
      - ${BHER_RUN}
      - --env
      - ${BHER_ENV}
      - --agent.heads
      - ${BHER_HEADS}
      - --n-test-rollouts
      - ${BHER_TEST_ROLLOUTS}
      - --out
      - /runs/${BHER_RUN}
