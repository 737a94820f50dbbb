# The router from the bher image (bher-router) instead of eclipse/zenoh, for a machine without
# that image. Laid over docker-compose.yml (and docker-compose.secure.yml, if used):
#
#   cd deploy && docker compose -f docker-compose.yml -f docker-compose.bher-router.yml \
#     up --build --scale actor=8
#
# bher-router takes zenohd's arguments (the configuration file, and the other routers to join
# from BHER_PEER_ROUTERS), so the mesh works with either router. It also leaves when the run is
# over (--exit-with-run: after the learner's stop), so nothing of the cluster keeps running
# once `docker compose up` has returned.
services:
  router:
    image: bher:latest
    pull_policy: never
    init: true
    command:
      - bher-router
      - -c
      - /etc/zenoh/router.json5
      - --cfg=connect/endpoints:${BHER_PEER_ROUTERS:-[]}
      - --exit-with-run
      - ${BHER_RUN}
    # exit 0 at the end of the run is final; a crash is restarted
    restart: on-failure
