# Secure mode: user/password authentication and access control at the router
# (deploy/zenoh/router-secure.json5). First write the credentials (docs/deploy.md):
#
#   deploy/zenoh/make-credentials.sh 3      # robots r1..r3 + service users
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.secure.yml up -d
#
# Each service mounts its own client config (deploy/zenoh/clients/<user>.json5, written by
# make-credentials.sh) as its SACP_ZENOH__CONFIG_FILE; the router reads credentials.txt.
# The bind mounts refuse to start when a file is missing instead of creating a directory.

services:
  router:
    command: ["-c", "/etc/zenoh/router-secure.json5"]

  costmap:
    environment:
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/secret.json5
    volumes:
      - type: bind
        source: ./zenoh/clients/costmap.json5
        target: /etc/sacplanner/zenoh/secret.json5
        read_only: true
        bind: { create_host_path: false }

  waypoint:
    environment:
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/secret.json5
    volumes:
      - type: bind
        source: ./zenoh/clients/waypoint.json5
        target: /etc/sacplanner/zenoh/secret.json5
        read_only: true
        bind: { create_host_path: false }

  inference:
    environment:
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/secret.json5
    volumes:
      - type: bind
        source: ./zenoh/clients/inference.json5
        target: /etc/sacplanner/zenoh/secret.json5
        read_only: true
        bind: { create_host_path: false }

  edge:
    environment:
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/secret.json5
    volumes:
      - type: bind
        source: ./zenoh/clients/worker.json5
        target: /etc/sacplanner/zenoh/secret.json5
        read_only: true
        bind: { create_host_path: false }

  # Simulated robots log in as user `sim`, which may act only as robots sim-*.
  sim-robot:
    environment:
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/secret.json5
    volumes:
      - type: bind
        source: ./zenoh/clients/sim.json5
        target: /etc/sacplanner/zenoh/secret.json5
        read_only: true
        bind: { create_host_path: false }
