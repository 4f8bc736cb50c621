# Mutual TLS, the recommended mode on any network you do not control end to end: every link
# is TLS, every client proves who it is with a certificate of the fleet's CA, and the
# router's access control (default deny) takes each certificate's common name as the
# client's identity (deploy/zenoh/router-mtls.json5). First issue the certificates
# (docs/deploy.md, "Mutual TLS"):
#
#   deploy/zenoh/make-certs.sh -n edge.example.com 3     # CA, router, robots r1..r3, services
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.mtls.yml up -d
#
# Every service reads the one client config client-mtls.json5 (in the image); its identity
# is the certificate mounted beside it as /etc/sacplanner/tls/client.{crt,key}. The bind
# mounts refuse to start when a file is missing instead of creating a directory.

x-ca: &ca
  type: bind
  source: ./zenoh/tls/ca.crt
  target: /etc/sacplanner/tls/ca.crt
  read_only: true
  bind: { create_host_path: false }

x-mtls-client: &mtls-client
  SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/client-mtls.json5
  SACP_ZENOH__CONNECT: tls/router:7447

services:
  router:
    environment:
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/router.json5
    volumes:
      - type: bind
        source: ./zenoh/router-mtls.json5
        target: /etc/sacplanner/zenoh/router.json5
        read_only: true
        bind: { create_host_path: false }
      - *ca
      - { type: bind, source: ./zenoh/tls/router.crt, target: /etc/sacplanner/tls/router.crt, read_only: true, bind: { create_host_path: false } }
      - { type: bind, source: ./zenoh/tls/router.key, target: /etc/sacplanner/tls/router.key, read_only: true, bind: { create_host_path: false } }
      # Its healthcheck logs in with the router's own certificate (subject router).
      - { type: bind, source: ./zenoh/tls/router.crt, target: /etc/sacplanner/tls/client.crt, read_only: true, bind: { create_host_path: false } }
      - { type: bind, source: ./zenoh/tls/router.key, target: /etc/sacplanner/tls/client.key, read_only: true, bind: { create_host_path: false } }
    healthcheck:
      test: ["CMD", "sacplanner", "health", "--router", "--config", "/etc/sacplanner/zenoh/client-mtls.json5", "--connect", "tls/localhost:7447", "--timeout", "5"]

  costmap:
    environment: *mtls-client
    volumes:
      - *ca
      - { type: bind, source: ./zenoh/tls/costmap.crt, target: /etc/sacplanner/tls/client.crt, read_only: true, bind: { create_host_path: false } }
      - { type: bind, source: ./zenoh/tls/costmap.key, target: /etc/sacplanner/tls/client.key, read_only: true, bind: { create_host_path: false } }

  waypoint:
    environment: *mtls-client
    volumes:
      - *ca
      - { type: bind, source: ./zenoh/tls/waypoint.crt, target: /etc/sacplanner/tls/client.crt, read_only: true, bind: { create_host_path: false } }
      - { type: bind, source: ./zenoh/tls/waypoint.key, target: /etc/sacplanner/tls/client.key, read_only: true, bind: { create_host_path: false } }

  inference:
    environment: *mtls-client
    volumes:
      - *ca
      - { type: bind, source: ./zenoh/tls/inference.crt, target: /etc/sacplanner/tls/client.crt, read_only: true, bind: { create_host_path: false } }
      - { type: bind, source: ./zenoh/tls/inference.key, target: /etc/sacplanner/tls/client.key, read_only: true, bind: { create_host_path: false } }

  edge:
    environment: *mtls-client
    volumes:
      - *ca
      - { type: bind, source: ./zenoh/tls/worker.crt, target: /etc/sacplanner/tls/client.crt, read_only: true, bind: { create_host_path: false } }
      - { type: bind, source: ./zenoh/tls/worker.key, target: /etc/sacplanner/tls/client.key, read_only: true, bind: { create_host_path: false } }

  # Simulated robots hold certificate sim, which may act only as robots sim-*.
  sim-robot:
    environment: *mtls-client
    volumes:
      - *ca
      - { type: bind, source: ./zenoh/tls/sim.crt, target: /etc/sacplanner/tls/client.crt, read_only: true, bind: { create_host_path: false } }
      - { type: bind, source: ./zenoh/tls/sim.key, target: /etc/sacplanner/tls/client.key, read_only: true, bind: { create_host_path: false } }
