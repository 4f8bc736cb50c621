# SACPlanner Edge on one edge box: a Zenoh router and the three edge services; simulated
# robots on demand. See docs/deploy.md.
#
#   docker compose -f deploy/docker-compose.yml up -d --build          # router + services
#   docker compose -f deploy/docker-compose.yml --profile sim up -d --scale sim-robot=3
#   docker compose -f deploy/docker-compose.yml --profile workers up -d router edge --scale edge=2
#                                        # pipeline workers sharing the robots, instead of the
#                                        # three services
#
# This file runs the INSECURE router (deploy/zenoh/router.json5): for a lab or an isolated
# robot network. Add docker-compose.secure.yml for user/password authentication and access
# control (docs/deploy.md, "Secure mode").
#
# Only the router's 7447/tcp is published: robots connect there. The services join the router
# as Zenoh clients over the internal network `edge` (no published ports, no way out).

name: sacplanner

x-sacplanner: &sacplanner
  image: ${SACP_IMAGE:-sacplanner-edge:0.1.0}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  init: true
  restart: unless-stopped
  networks: [edge]
  depends_on:
    router:
      condition: service_started
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  logging:
    driver: json-file
    options: { max-size: "10m", max-file: "3" }

x-healthcheck: &healthcheck
  interval: 15s
  timeout: 10s
  retries: 3
  start_period: 30s

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh:/etc/zenoh:ro
    environment:
      RUST_LOG: ${ZENOH_LOG:-info}
    ports:
      - "${SACP_ROUTER_PORT:-7447}:7447/tcp"
    networks: [edge, robots]
    init: true
    restart: unless-stopped
    logging:
      driver: json-file
      options: { max-size: "10m", max-file: "3" }

  costmap:
    <<: *sacplanner
    command: ["serve", "--only", "costmap"]
    environment:
      SACP_ZENOH__MODE: client
      SACP_ZENOH__CONNECT: tcp/router:7447
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/client.json5
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "sacplanner", "health", "--service", "costmap", "--timeout", "5"]

  waypoint:
    <<: *sacplanner
    command: ["serve", "--only", "waypoint"]
    environment:
      SACP_ZENOH__MODE: client
      SACP_ZENOH__CONNECT: tcp/router:7447
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/client.json5
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "sacplanner", "health", "--service", "waypoint", "--timeout", "5"]

  inference:
    <<: *sacplanner
    command: ["serve", "--only", "inference"]
    environment:
      SACP_ZENOH__MODE: client
      SACP_ZENOH__CONNECT: tcp/router:7447
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/client.json5
      # Default local planner: sac (the shipped policy), dwa or sp.
      SACP_PLANNER: ${SACP_PLANNER:-sac}
      SACP_BATCH_WINDOW_MS: ${SACP_BATCH_WINDOW_MS:-2}
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "sacplanner", "health", "--service", "inference", "--timeout", "5"]

  # Pipeline workers: `--profile workers up -d router edge --scale edge=N`, instead of the three
  # services above. Each replica is one worker (a robot's whole pipeline in one process); the
  # replicas share the robots by rendezvous hashing of the robot ids over their liveliness
  # tokens (instance <container hostname>-<pid>-w0) and take over a stopped one's robots.
  edge:
    <<: *sacplanner
    profiles: [workers]
    command: ["serve", "--workers", "1"]
    environment:
      SACP_ZENOH__MODE: client
      SACP_ZENOH__CONNECT: tcp/router:7447
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/client.json5
      SACP_PLANNER: ${SACP_PLANNER:-sac}
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "sacplanner", "health", "--service", "worker", "--timeout", "5"]

  # Simulated robots: `--profile sim up --scale sim-robot=N`. Each replica is one robot in its
  # own simulated world; its id is sim-<container hostname>, unique per replica.
  sim-robot:
    <<: *sacplanner
    profiles: [sim]
    depends_on:
      router:
        condition: service_started
      inference:
        condition: service_healthy
    entrypoint: ["/bin/sh", "-c"]
    command:
      - exec sacplanner agent --driver sim --robot-id "sim-$${HOSTNAME}" --scenario ${SIM_SCENARIO:-c1}
    environment:
      SACP_ZENOH__MODE: client
      SACP_ZENOH__CONNECT: tcp/router:7447
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/client.json5
      SACP_CONNECT_TIMEOUT_S: "60"
    # Ctrl-C semantics: the agent stops its robot and prints its JSON summary.
    stop_signal: SIGINT
    healthcheck:
      disable: true

networks:
  # The services' network: internal, so nothing on it is reachable from outside (and nothing
  # on it reaches out); only the router is also on `robots`, where 7447 is published.
  edge:
    driver: bridge
    internal: true
  robots:
    driver: bridge
