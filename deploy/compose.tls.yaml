# TLS and user/password authentication on top of compose.yaml:
#
#   docker compose -f deploy/compose.yaml -f deploy/compose.tls.yaml up --build --scale detector=4
#
# Secrets come from ${VTWIN_SECRETS_DIR:-./secrets} (README, "Security", makes them with
# openssl): ca.pem, router.key, router.pem (its certificate must name the host `router`, and
# `localhost` for clients on the host), users (one `user:password` line per client) and one
# <user>.password per service. Compose mounts each at /run/secrets/<name>. Only the router
# reads `users` and its key. The router's access control comes from the site file
# (`vtwin router --access-control`): each service publishes only its own messages under its
# own user (detector, tracker, collision, logger); any other user may only read collision
# messages and status and query the history.
name: vtwin

x-tls-env: &tls-env
  VTWIN_ZENOH_CONNECT: tls/router:7447
  VTWIN_ZENOH_CONFIG: /etc/vtwin/zenoh/client-tls.json5
  VTWIN_SITE: /site/site.yaml
  VTWIN_HEALTH_FILE: /tmp/vtwin-alive

services:
  router:
    command: ["vtwin", "router", "--zenoh-config", "/etc/vtwin/zenoh/router-tls.json5",
              "--access-control", "/site/site.yaml"]
    # TLS and passwords: the port is published on every interface (the plain one on loopback).
    ports: !override
      - "${VTWIN_HOST_PORT:-7447}:7447"
    volumes:
      - ${VTWIN_SITE_DIR:-./twin-site}:/site:ro
    secrets:
      - router.key
      - router.pem
      - users

  detector:
    environment:
      <<: *tls-env
      VTWIN_ZENOH_USER: detector  # any camera of the site: replicas claim one each
      VTWIN_ZENOH_PASSWORD_FILE: /run/secrets/detector.password
      VTWIN_SOURCE: /site/${VTWIN_SCENARIO:-s000}/{camera}.mp4
      VTWIN_START_AT: clock
    secrets: [ca.pem, detector.password]

  tracker:
    environment:
      <<: *tls-env
      VTWIN_ZENOH_USER: tracker
      VTWIN_ZENOH_PASSWORD_FILE: /run/secrets/tracker.password
    secrets: [ca.pem, tracker.password]

  collision:
    environment:
      <<: *tls-env
      VTWIN_ZENOH_USER: collision
      VTWIN_ZENOH_PASSWORD_FILE: /run/secrets/collision.password
    secrets: [ca.pem, collision.password]

  logger:
    environment:
      <<: *tls-env
      VTWIN_ZENOH_USER: logger
      VTWIN_ZENOH_PASSWORD_FILE: /run/secrets/logger.password
      VTWIN_DB: /data/collisions.sqlite
    secrets: [ca.pem, logger.password]

secrets:
  ca.pem:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/ca.pem
  router.key:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/router.key
  router.pem:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/router.pem
  users:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/users
  detector.password:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/detector.password
  tracker.password:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/tracker.password
  collision.password:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/collision.password
  logger.password:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/logger.password
