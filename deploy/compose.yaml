# vtwin on one host: a Zenoh router, N detectors (one camera each, claimed automatically),
# the fusion tracker, the collision service and the logger.
#
#   vtwin twin suite --out deploy/twin-site --scenarios 1 --collision-share 1
#   vtwin paths build --site deploy/twin-site/site.yaml --out deploy/twin-site/paths.json
#   docker compose -f deploy/compose.yaml up --build --scale detector=4
#   vtwin watch            # on the host: subscribes vtwin/**/collision via 127.0.0.1:7447
#
# VTWIN_SITE_DIR (default ./twin-site) is mounted read-only at /site; detectors read
# /site/$VTWIN_SCENARIO/<camera>.mp4 (set VTWIN_SOURCE to an RTSP pattern for real cameras,
# e.g. rtsp://cams.local/{camera}), file replays looped in step with the wall clock so that
# detectors started one after another show the same instant. The router image is ours
# (`vtwin router`), the same eclipse-zenoh version as the services (pinned in pyproject.toml).
#
# This router is plain TCP without authentication, so its port is published on the host's
# loopback only (VTWIN_HOST_PORT, default 7447): clients on this host and the containers reach
# it, nothing else. Anything wider (detectors on other boxes, clients over the network) takes
# compose.tls.yaml on top: TLS and a password per client.
name: vtwin

x-service: &service
  image: vtwin:latest
  restart: unless-stopped
  # Each service touches $VTWIN_HEALTH_FILE from its main loop once a second: older than 10 s
  # means the loop hung (a dead process is restarted by the restart policy anyway).
  healthcheck:
    test: ["CMD", "python", "-c", "import os, sys, time; sys.exit(time.time() - os.path.getmtime('/tmp/vtwin-alive') > 10)"]
    interval: 10s
    timeout: 3s
    start_period: 30s
    retries: 3
  volumes:
    - ${VTWIN_SITE_DIR:-./twin-site}:/site:ro
  depends_on:
    router:
      condition: service_healthy

x-env: &env
  VTWIN_ZENOH_CONNECT: tcp/router:7447
  VTWIN_SITE: /site/site.yaml
  VTWIN_HEALTH_FILE: /tmp/vtwin-alive

services:
  router:
    image: vtwin:latest
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    restart: unless-stopped
    command: ["vtwin", "router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "127.0.0.1:${VTWIN_HOST_PORT:-7447}:7447"
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1)"]
      interval: 5s
      timeout: 2s
      retries: 12

  detector:
    <<: *service
    command: ["vtwin", "detector", "--camera", "auto", "--loop"]
    environment:
      <<: *env
      VTWIN_SOURCE: /site/${VTWIN_SCENARIO:-s000}/{camera}.mp4
      VTWIN_START_AT: clock
    deploy:
      replicas: 4

  tracker:
    <<: *service
    command: ["vtwin", "tracker"]
    environment:
      <<: *env
      VTWIN_TURN_COUNTS: /data/turn-counts.json   # the route prior it learns, kept across restarts
    volumes:
      - ${VTWIN_SITE_DIR:-./twin-site}:/site:ro
      - vtwin-db:/data

  collision:
    <<: *service
    command: ["vtwin", "collision"]
    environment:
      <<: *env

  logger:
    <<: *service
    command: ["vtwin", "logger"]
    environment:
      <<: *env
      VTWIN_DB: /data/collisions.sqlite
    volumes:
      - ${VTWIN_SITE_DIR:-./twin-site}:/site:ro
      - vtwin-db:/data

volumes:
  vtwin-db:
