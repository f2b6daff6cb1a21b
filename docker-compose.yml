# gleam on one machine with Docker: a host and three nodes whose synthetic cameras orbit the chrome
# sphere 120 degrees apart. Results (each node's cubemap, stats.json, ...) land in ./gleam-results/compose.
# The cameras are gleam-demo's (gleam_demo/cameras.py): 8-bit, each with its own exposure and colour
# gain, bracketed as the scene needs (--bracket auto, at most 4 stops between frames;
# tests/unit/test_compose_file.py keeps the two the same).
#
#   docker compose up --build          # Ctrl-C stops everything
#   GLEAM_POLICY=freshness-6 GLEAM_BANDWIDTH=128kB/s docker compose up
#   GLEAM_LINK_RATE=512kbit GLEAM_LINK_DELAY=20ms docker compose up   # also shape each node's link with tc
#
# Settings (environment variables of the shell running `docker compose`, or a .env file beside this one):
#   GLEAM_POLICY        policy preset for every node (resolution-1 ... freshness-6), default coverage-4
#   GLEAM_BANDWIDTH     each node's uplink cap (gleam's own token bucket), default 64kB/s
#   GLEAM_LINK_RATE     optional tc rate of each node's link, both directions (tc units: 512kbit, 64kbps); default off
#   GLEAM_LINK_DELAY    optional extra delay each way on each node's link (e.g. 20ms); default off
#   GLEAM_LOG_LEVEL     DEBUG, INFO, WARNING (any case); default INFO
#   GLEAM_HOST_PORT     host port published on this machine, default 5555 (for nodes on other devices)

# One image, built once by the host service (pull_policy: build: never fetched from a registry) and
# reused by every node (pull_policy: never).
x-node: &node
  image: gleam-local:latest
  pull_policy: never
  depends_on:
    - host
  # NET_ADMIN lets the entry point run tc inside the container's own network namespace only.
  cap_add:
    - NET_ADMIN
  entrypoint: ["gleam-shaped-link"]
  environment:
    GLEAM_LINK_RATE: "${GLEAM_LINK_RATE:-}"
    GLEAM_LINK_DELAY: "${GLEAM_LINK_DELAY:-}"
  volumes:
    - ./gleam-results/compose:/results
  stop_signal: SIGTERM
  stop_grace_period: 10s

services:
  host:
    build: .
    image: gleam-local:latest
    pull_policy: build
    command:
      - gleam-host
      - --bind
      - tcp://0.0.0.0:5555
      - --log-level
      - "${GLEAM_LOG_LEVEL:-INFO}"
    ports:
      - "${GLEAM_HOST_PORT:-5555}:5555"
    stop_signal: SIGTERM
    stop_grace_period: 10s

  node-0:
    <<: *node
    command:
      - gleam-node
      - run
      - --camera
      - synthetic:azimuth=0,ldr=1
      - --host
      - tcp://host:5555
      - --node-id
      - node-0
      - --policy
      - "${GLEAM_POLICY:-coverage-4}"
      - --bandwidth
      - "${GLEAM_BANDWIDTH:-64kB/s}"
      - --out
      - /results/node-0
      - --log-level
      - "${GLEAM_LOG_LEVEL:-INFO}"
      - --bracket
      - auto
      - --bracket-stops
      - "4"
      - --exposure
      - "0.03125"

  node-1:
    <<: *node
    command:
      - gleam-node
      - run
      - --camera
      - synthetic:azimuth=120,ldr=1,gain=0.6:0.8:1.3
      - --host
      - tcp://host:5555
      - --node-id
      - node-1
      - --policy
      - "${GLEAM_POLICY:-coverage-4}"
      - --bandwidth
      - "${GLEAM_BANDWIDTH:-64kB/s}"
      - --out
      - /results/node-1
      - --log-level
      - "${GLEAM_LOG_LEVEL:-INFO}"
      - --bracket
      - auto
      - --bracket-stops
      - "4"
      - --exposure
      - "0.0441942"

  node-2:
    <<: *node
    command:
      - gleam-node
      - run
      - --camera
      - synthetic:azimuth=240,ldr=1,gain=1.5:1.1:0.75
      - --host
      - tcp://host:5555
      - --node-id
      - node-2
      - --policy
      - "${GLEAM_POLICY:-coverage-4}"
      - --bandwidth
      - "${GLEAM_BANDWIDTH:-64kB/s}"
      - --out
      - /results/node-2
      - --log-level
      - "${GLEAM_LOG_LEVEL:-INFO}"
      - --bracket
      - auto
      - --bracket-stops
      - "4"
      - --exposure
      - "0.015625"
