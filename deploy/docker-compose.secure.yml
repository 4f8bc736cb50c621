# User/password over TLS: every link is TLS (the router proves itself with its certificate),
# every client logs in with a user name and password, and access control (default deny) at
# the router lets each user do only its job (deploy/zenoh/router-secure.json5). The option
# for clients that cannot hold a certificate of their own; mutual TLS
# (docker-compose.mtls.yml) is the recommended mode. First the router's certificate, then
# the credentials (docs/deploy.md, "User/password over TLS"):
#
#   deploy/zenoh/make-certs.sh -n edge.example.com 3
#   deploy/zenoh/make-credentials.sh 3      # robots r1..r3 + service users
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.secure.yml up -d
#
# Each service mounts its own client config (deploy/zenoh/clients/<user>.json5, written by
# make-credentials.sh) as its SACP_ZENOH__CONFIG_FILE, and the fleet's CA to check the
# router with; the router reads credentials.txt. The bind mounts refuse to start when a file
# is missing instead of creating a directory.

x-ca: &ca
  type: bind
  source: ./zenoh/tls/ca.crt
  target: /etc/sacplanner/tls/ca.crt
  read_only: true
  bind: { create_host_path: false }

x-secret-client: &secret-client
  SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/secret.json5
  SACP_ZENOH__CONNECT: tls/router:7447

services:
  router:
    volumes:
      - type: bind
        source: ./zenoh/router-secure.json5
        target: /etc/sacplanner/zenoh/router.json5
        read_only: true
        bind: { create_host_path: false }
      # Readable by the router's user 10001 (docs/deploy.md).
      - type: bind
        source: ./zenoh/credentials.txt
        target: /etc/sacplanner/zenoh/credentials.txt
        read_only: true
        bind: { create_host_path: false }
      - *ca
      - { type: bind, source: ./zenoh/tls/router.crt, target: /etc/sacplanner/tls/router.crt, read_only: true, bind: { create_host_path: false } }
      - { type: bind, source: ./zenoh/tls/router.key, target: /etc/sacplanner/tls/router.key, read_only: true, bind: { create_host_path: false } }
      # Its healthcheck logs in as user router.
      - { type: bind, source: ./zenoh/clients/router.json5, target: /etc/sacplanner/zenoh/secret.json5, read_only: true, bind: { create_host_path: false } }
    healthcheck:
      test: ["CMD", "sacplanner", "health", "--router", "--config", "/etc/sacplanner/zenoh/secret.json5", "--connect", "tls/localhost:7447", "--timeout", "5"]

  costmap:
    environment: *secret-client
    volumes:
      - *ca
      - { type: bind, source: ./zenoh/clients/costmap.json5, target: /etc/sacplanner/zenoh/secret.json5, read_only: true, bind: { create_host_path: false } }

  waypoint:
    environment: *secret-client
    volumes:
      - *ca
      - { type: bind, source: ./zenoh/clients/waypoint.json5, target: /etc/sacplanner/zenoh/secret.json5, read_only: true, bind: { create_host_path: false } }

  inference:
    environment: *secret-client
    volumes:
      - *ca
      - { type: bind, source: ./zenoh/clients/inference.json5, target: /etc/sacplanner/zenoh/secret.json5, read_only: true, bind: { create_host_path: false } }

  edge:
    environment: *secret-client
    volumes:
      - *ca
      - { type: bind, source: ./zenoh/clients/worker.json5, target: /etc/sacplanner/zenoh/secret.json5, read_only: true, bind: { create_host_path: false } }

  # Simulated robots log in as user `sim`, which may act only as robots sim-*.
  sim-robot:
    environment: *secret-client
    volumes:
      - *ca
      - { type: bind, source: ./zenoh/clients/sim.json5, target: /etc/sacplanner/zenoh/secret.json5, read_only: true, bind: { create_host_path: false } }
