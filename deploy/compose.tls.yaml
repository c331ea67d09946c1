# TLS and user/password authentication on top of compose.yaml:
#
#   docker compose -f deploy/compose.yaml -f deploy/compose.tls.yaml up --build --scale detector=4
#
# Secrets come from ${VTWIN_SECRETS_DIR:-./secrets} (README, "Security", makes them with
# openssl): ca.pem, router.key, router.pem (its certificate must name the host `router`, and
# `localhost` for clients on the host), users (one `user:password` line per client) and
# vtwin.password (the services' password; user `vtwin`). Compose mounts each at
# /run/secrets/<name>. Only the router reads `users` and its key.
name: vtwin

x-tls-env: &tls-env
  VTWIN_ZENOH_CONNECT: tls/router:7447
  VTWIN_ZENOH_CONFIG: /etc/vtwin/zenoh/client-tls.json5
  VTWIN_ZENOH_USER: vtwin
  VTWIN_ZENOH_PASSWORD_FILE: /run/secrets/vtwin.password
  VTWIN_SITE: /site/site.yaml
  VTWIN_HEALTH_FILE: /tmp/vtwin-alive

x-client-secrets: &client-secrets
  - ca.pem
  - vtwin.password

services:
  router:
    command: ["vtwin", "router", "--zenoh-config", "/etc/vtwin/zenoh/router-tls.json5"]
    # TLS and passwords: the port is published on every interface (the plain one on loopback).
    ports: !override
      - "${VTWIN_HOST_PORT:-7447}:7447"
    secrets:
      - router.key
      - router.pem
      - users

  detector:
    environment:
      <<: *tls-env
      VTWIN_SOURCE: /site/${VTWIN_SCENARIO:-s000}/{camera}.mp4
      VTWIN_START_AT: clock
    secrets: *client-secrets

  tracker:
    environment:
      <<: *tls-env
    secrets: *client-secrets

  collision:
    environment:
      <<: *tls-env
    secrets: *client-secrets

  logger:
    environment:
      <<: *tls-env
      VTWIN_DB: /data/collisions.sqlite
    secrets: *client-secrets

secrets:
  ca.pem:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/ca.pem
  router.key:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/router.key
  router.pem:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/router.pem
  users:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/users
  vtwin.password:
    file: ${VTWIN_SECRETS_DIR:-./secrets}/vtwin.password
