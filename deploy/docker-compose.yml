# SACPlanner Edge on one edge box: a Zenoh router and the three edge services; simulated
# robots on demand. See docs/deploy.md.
#
#   docker compose -f deploy/docker-compose.yml up -d --build          # router + services
#   docker compose -f deploy/docker-compose.yml --profile sim up -d --scale sim-robot=3
#   docker compose -f deploy/docker-compose.yml --profile workers up -d router edge --scale edge=2
#                                        # pipeline workers sharing the robots, instead of the
#                                        # three services
#   docker compose -f deploy/docker-compose.yml --profile monitoring up -d
#                                        # + Prometheus and Grafana (http://127.0.0.1:3000)
#
# This file runs the INSECURE router (deploy/zenoh/router.json5, plain tcp/): for a lab or an
# isolated robot network. On any other network add docker-compose.mtls.yml (mutual TLS, the
# recommended mode) or docker-compose.secure.yml (user/password over TLS): docs/deploy.md.
#
# Only the router's 7447/tcp is published: robots connect there. The services join the router
# as Zenoh clients over the internal network `edge` (no published ports, no way out). Every
# container runs as user 10001 on a read-only root filesystem (a tmpfs on /tmp), with no
# capabilities and bounded CPU, memory and processes; variables: deploy/.env.example.
# Every SACPlanner service serves Prometheus metrics on 9464 inside `edge` (not published);
# the monitoring profile's Prometheus scrapes them and Grafana, on 127.0.0.1 only, shows them.

name: sacplanner

# What every container has, the official monitoring images included.
x-locked: &locked
  init: true
  restart: unless-stopped
  read_only: true
  tmpfs: ["/tmp:size=64m,mode=1777"]
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  pids_limit: 256
  logging:
    driver: json-file
    options: { max-size: "10m", max-file: "3" }

x-hardened: &hardened
  <<: *locked
  image: ${SACP_IMAGE:-sacplanner-edge:0.1.0}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  user: "10001:10001"

x-sacplanner: &sacplanner
  <<: *hardened
  networks: [edge]
  depends_on:
    router:
      condition: service_healthy
  deploy:
    resources:
      limits: { cpus: "1.0", memory: 1g }

x-healthcheck: &healthcheck
  interval: 15s
  timeout: 10s
  retries: 3
  start_period: 30s

services:
  # The Zenoh router, the project's own (`sacplanner router`: zenoh's router in the image's
  # eclipse-zenoh, the one the tests run), configured by the mounted router config. Healthy
  # once a client session links to it; the services wait for that.
  router:
    <<: *hardened
    command: ["router"]
    environment:
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/router.json5
      # Deeper transmit queues than Zenoh's 2 batches, for a busy edge box (common/config.py).
      SACP_ZENOH__TX_QUEUE_BATCHES: "16"
      # Zenoh's log level (a refused certificate or login shows at warn).
      RUST_LOG: ${ZENOH_LOG:-warn}
    volumes:
      - type: bind
        source: ./zenoh/router.json5
        target: /etc/sacplanner/zenoh/router.json5
        read_only: true
        bind: { create_host_path: false }
    ports:
      - "${SACP_ROUTER_PORT:-7447}:7447/tcp"
    networks: [edge, robots]
    deploy:
      resources:
        limits: { cpus: "1.0", memory: 512m }
    healthcheck:
      <<: *healthcheck
      start_period: 10s
      test: ["CMD", "sacplanner", "health", "--router", "--config", "/etc/sacplanner/zenoh/client.json5", "--connect", "tcp/127.0.0.1:7447", "--timeout", "5"]

  costmap:
    <<: *sacplanner
    command: ["serve", "--only", "costmap"]
    environment:
      SACP_ZENOH__MODE: client
      SACP_ZENOH__CONNECT: tcp/router:7447
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/client.json5
      SACP_ZENOH__TX_QUEUE_BATCHES: "16"
      SACP_KEY_PREFIX: ${SACP_KEY_PREFIX:-sacp}
      SACP_METRICS__PORT: "9464"
      SACP_METRICS__ADDR: 0.0.0.0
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
      SACP_ZENOH__TX_QUEUE_BATCHES: "16"
      SACP_KEY_PREFIX: ${SACP_KEY_PREFIX:-sacp}
      SACP_METRICS__PORT: "9464"
      SACP_METRICS__ADDR: 0.0.0.0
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
      SACP_ZENOH__TX_QUEUE_BATCHES: "16"
      SACP_KEY_PREFIX: ${SACP_KEY_PREFIX:-sacp}
      SACP_METRICS__PORT: "9464"
      SACP_METRICS__ADDR: 0.0.0.0
      # Default local planner: sac (the shipped policy), dwa or sp.
      SACP_PLANNER: ${SACP_PLANNER:-sac}
      SACP_BATCH_WINDOW_MS: ${SACP_BATCH_WINDOW_MS:-2}
    deploy:
      resources:
        limits: { cpus: "${SACP_INFERENCE_CPUS:-2.0}", memory: 2g }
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
      SACP_ZENOH__TX_QUEUE_BATCHES: "16"
      SACP_KEY_PREFIX: ${SACP_KEY_PREFIX:-sacp}
      SACP_METRICS__PORT: "9464"
      SACP_METRICS__ADDR: 0.0.0.0
      SACP_PLANNER: ${SACP_PLANNER:-sac}
    # One worker plans on one core (torch on one thread): the limit is that core.
    deploy:
      resources:
        limits: { cpus: "1.0", memory: 1536m }
    healthcheck:
      <<: *healthcheck
      # --this-host: this replica's own workers (with --scale edge=N the others answer too).
      test: ["CMD", "sacplanner", "health", "--service", "worker", "--this-host", "--timeout", "5"]

  # Simulated robots: `--profile sim up --scale sim-robot=N`. Each replica is one robot in its
  # own simulated world; its id is sim-<container hostname>, unique per replica.
  sim-robot:
    <<: *sacplanner
    profiles: [sim]
    depends_on:
      router:
        condition: service_healthy
      inference:
        condition: service_healthy
    entrypoint: ["/bin/sh", "-c"]
    command:
      - exec sacplanner agent --driver sim --robot-id "sim-$${HOSTNAME}" --scenario ${SIM_SCENARIO:-c1}
    environment:
      SACP_ZENOH__MODE: client
      SACP_ZENOH__CONNECT: tcp/router:7447
      SACP_ZENOH__CONFIG_FILE: /etc/sacplanner/zenoh/client.json5
      SACP_KEY_PREFIX: ${SACP_KEY_PREFIX:-sacp}
      SACP_METRICS__PORT: "9464"
      SACP_METRICS__ADDR: 0.0.0.0
      SACP_CONNECT_TIMEOUT_S: "60"
    # Ctrl-C semantics: the agent stops its robot and prints its JSON summary.
    stop_signal: SIGINT
    healthcheck:
      disable: true

  # Monitoring: `--profile monitoring up -d`. Prometheus (deploy/prometheus/prometheus.yml)
  # scrapes every SACPlanner container on the internal network; Grafana shows the fleet
  # dashboard (deploy/grafana) on 127.0.0.1 only, anonymous viewers read-only.
  prometheus:
    <<: *locked
    image: prom/prometheus:v3.5.0
    profiles: [monitoring]
    user: "65534:65534"
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--storage.tsdb.retention.time=7d"]
    volumes:
      - type: bind
        source: ./prometheus/prometheus.yml
        target: /etc/prometheus/prometheus.yml
        read_only: true
        bind: { create_host_path: false }
      - prometheus-data:/prometheus
    networks: [edge, monitoring]
    deploy:
      resources:
        limits: { cpus: "0.5", memory: 512m }

  grafana:
    <<: *locked
    image: grafana/grafana:12.1.0
    profiles: [monitoring]
    user: "472:0"
    depends_on: [prometheus]
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/sacplanner-fleet.json
    volumes:
      - type: bind
        source: ./grafana/provisioning
        target: /etc/grafana/provisioning
        read_only: true
        bind: { create_host_path: false }
      - type: bind
        source: ./grafana/dashboards
        target: /var/lib/grafana/dashboards
        read_only: true
        bind: { create_host_path: false }
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:${SACP_GRAFANA_PORT:-3000}:3000/tcp"
    networks: [monitoring]
    deploy:
      resources:
        limits: { cpus: "0.5", memory: 512m }

volumes:
  prometheus-data:
  grafana-data:

networks:
  # The services' network: internal, so nothing on it is reachable from outside (and nothing
  # on it reaches out); only the router is also on `robots`, where 7447 is published.
  edge:
    driver: bridge
    internal: true
  robots:
    driver: bridge
  # Prometheus to Grafana, and Grafana's published port (bound to 127.0.0.1).
  monitoring:
    driver: bridge
