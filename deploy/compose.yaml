# EXO-UL8 control stack on one host of the lab network (docs/deploy.md).
#
#   cd deploy && docker compose up                           # simulated stack (profiles "sim,composed", from .env)
#   docker compose --env-file hardware.env up                # the lab's hardware (profiles "hardware,composed")
#   COMPOSE_PROFILES=sim,composed,mirror docker compose up   # + the mirror service
#   COMPOSE_PROFILES=sim,separate docker compose up          # one container per estimator and reference
#   docker compose run --rm operator exo arm --arm right     # operator tools (profile "tools")
#
# Layout (issue 11: composed per arm is faster and cheaper): profile "composed" runs ONE control
# container per arm, `exo run estimator reference --arm X` (identity "control"); profile "separate"
# runs estimator-X and reference-X as two containers (identities "estimator", "reference"). Exactly
# one of the two: without either nothing computes a reference and both arms hold; with both,
# reference-X and control-X share one container_name, which compose refuses.
#
# Services come up in hold and never restart into motion: the reference service starts in hold
# ("not_armed") and moves nothing until an operator re-arms it (`exo arm`), e-stop and faults latch
# hold, and sensor_io holds the drives when no fresh reference arrives. That is why
# `restart: unless-stopped` is safe here. An UNHEALTHY process ends itself (exo_runtime/watchdog.py,
# EXO_WATCHDOG: stalled, a latched fault, a lost router) and a stopped one is killed by its own
# healthcheck, so restart: brings it back, as a new run, in hold (docs/deploy.md, section 5).
#
# Every service talks to the router only, in client mode, with its own identity
# (/etc/exo/zenoh/client-<role>.json5); the router's access control (zenoh/router.json5) decides what
# each identity may publish and read. A container gets only its own client config.
#
# Variables (defaults in brackets; set them in .env / hardware.env / the shell):
#   COMPOSE_PROFILES        [sim,composed]                 sim | hardware, composed | separate, plus mirror,
#                                                          tools, viewer
#   EXO_VIEWER_BIND         [127.0.0.1]                    host address the viewer's WebSocket is published on
#   EXO_VIEWER_PORT         [8765]                         host port of the viewer (Foxglove WebSocket)
#   EXO_CONFIG_DIR          [./config]                     directory of the deployment TOML
#   EXO_CONFIG_FILE         [default.toml]                 the deployment TOML, the same for every service
#   EXO_ZENOH_CREDENTIALS   [./zenoh/dev-credentials.txt]  the router's user:password dictionary
#   EXO_ZENOH_CLIENT_DIR    [./zenoh]                      directory of the client-<role>.json5 files
#   EXO_ZENOH_ROUTER_CONFIG [./zenoh/router.json5]         the router's config (the lab's: TLS, from
#                                                          make_lab_credentials.py)
#   EXO_ROUTER_ADDRESS      [127.0.0.1]                    THE router address: the host address its port is
#                                                          published on, and the one the host-network CAN
#                                                          services connect to (the lab NIC's, in hardware.env)
#   EXO_ROUTER_PORT         [7447]                         host port of the router
#   EXO_REALTIME            []                             real-time options of the other service processes
#   EXO_REALTIME_SENSOR_IO  [policy=fifo,priority=80,lock_memory=true]  sensor_io's (docs/realtime.md; the
#   EXO_REALTIME_CONTROL    [policy=fifo,priority=70,lock_memory=true]  control containers'; empty = none;
#                                                          skipped with one log line where not permitted)
#   EXO_WATCHDOG            [stall_s=10,fault_s=5,router_s=60,heartbeat_file=/tmp/exo-heartbeat]
#                                                          the in-process watchdog (empty = off)
#   EXO_ROUTER_PROTOCOL     [tcp]                          tcp | tls (the lab: tls, see make_lab_credentials.py)
#   EXO_ARM_IDENTITY_RIGHT / _LEFT [empty]                 per-arm identities (make_lab_credentials.py
#                                                          --per-arm): "-right" / "-left" mount
#                                                          client-<role>-right.json5 for that arm's
#                                                          sensor_io and control (or estimator and
#                                                          reference)
# The defaults are the repository's DEVELOPMENT ONLY credentials: a lab sets its own (docs/deploy.md).
# Bind mounts use the long syntax with create_host_path: false, so a missing file (e.g. the lab's
# credentials) stops `up` with an error instead of Docker creating an empty directory in its place.

name: exo-ul8

x-exo-service: &exo-service
  image: exo-ul8:dev
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  # start once the router answers (its healthcheck); a service that still cannot reach it retries
  # with backoff, one log line per attempt (docs/deploy.md, section 5)
  depends_on:
    router:
      condition: service_healthy
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  stop_signal: SIGTERM
  stop_grace_period: 10s
  environment: &exo-env
    # real-time options of the process (docs/realtime.md), e.g. "policy=fifo,priority=70,cpus=3"; an
    # option the container may not use is skipped with one log line
    EXO_REALTIME: "${EXO_REALTIME:-}"
    # the in-process watchdog (exo_runtime/watchdog.py): a stalled process (no heartbeat for stall_s)
    # exits 1, a component fault latched for fault_s or no router for router_s exits 3; restart:
    # brings it back in hold. The heartbeat file is what the healthcheck's first step reads.
    EXO_WATCHDOG: "${EXO_WATCHDOG-stall_s=10,fault_s=5,router_s=60,heartbeat_file=/tmp/exo-heartbeat}"

# The control path (sensor_io, control): may use SCHED_FIFO and lock its memory (docs/realtime.md).
# SYS_NICE covers a root process and nice < 0; the rtprio and memlock limits that let the
# unprivileged user (uid 10001) use SCHED_FIFO and mlockall are in compose.realtime.yaml, which the
# lab's hardware.env adds (COMPOSE_FILE): an engine that may not raise hard limits (rootless podman,
# a container in a container) refuses to start a container that asks for them, so the default stack
# does not. Where a kernel or engine refuses an option, it is skipped with one log line and the
# service runs on.
x-realtime: &realtime
  cap_add: [SYS_NICE]

x-healthcheck: &healthcheck
  interval: 10s
  timeout: 5s
  retries: 3
  start_period: 30s

services:
  # ------------------------------------------------------------------ Zenoh router
  router:
    image: eclipse/zenoh:1.10.2
    init: true
    restart: unless-stopped
    # the image's entrypoint runs `/zenohd <these arguments>`; no REST plugin (it would bypass the ACL)
    command: ["--config", "/etc/zenoh/router.json5", "--rest-http-port", "none"]
    ports:
      - "${EXO_ROUTER_ADDRESS:-127.0.0.1}:${EXO_ROUTER_PORT:-7447}:7447/tcp"
    # healthy = listening on 7447 (a LISTEN socket in its own network namespace; busybox sh + grep of
    # the image): zenohd opens the port only after its config, credentials and ACL loaded
    healthcheck:
      test: [CMD-SHELL, "grep -q ':1D17 00000000:0000 0A' /proc/net/tcp"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 10s
    volumes:
      - type: bind
        source: "${EXO_ZENOH_ROUTER_CONFIG:-./zenoh/router.json5}"
        target: /etc/zenoh/router.json5
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CREDENTIALS:-./zenoh/dev-credentials.txt}"
        target: /etc/zenoh/credentials.txt
        read_only: true
        bind: {create_host_path: false}
    environment:
      RUST_LOG: info

  # ------------------------------------------------------------------ sensor_io, simulated (profile sim)
  sensor-io-sim-right:
    <<: [*exo-service, *realtime]
    profiles: [sim]
    # the same container name as sensor-io-can-right: compose refuses to run both (one sensor_io per arm)
    container_name: exo-sensor-io-right
    environment:
      <<: *exo-env
      EXO_REALTIME: "${EXO_REALTIME_SENSOR_IO-policy=fifo,priority=80,lock_memory=true}"
    command: [exo-sensor-io, --backend, sim,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, right,
              --zenoh-config, /etc/exo/zenoh/client-sensor_io.json5]
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-sensor_io${EXO_ARM_IDENTITY_RIGHT:-}.json5"
        target: /etc/exo/zenoh/client-sensor_io.json5
        read_only: true
        bind: {create_host_path: false}
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, sensor_io, --arm, right,
             --zenoh-config, /etc/exo/zenoh/client-sensor_io.json5]

  sensor-io-sim-left:
    <<: [*exo-service, *realtime]
    profiles: [sim]
    container_name: exo-sensor-io-left
    environment:
      <<: *exo-env
      EXO_REALTIME: "${EXO_REALTIME_SENSOR_IO-policy=fifo,priority=80,lock_memory=true}"
    command: [exo-sensor-io, --backend, sim,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, left,
              --zenoh-config, /etc/exo/zenoh/client-sensor_io.json5]
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-sensor_io${EXO_ARM_IDENTITY_LEFT:-}.json5"
        target: /etc/exo/zenoh/client-sensor_io.json5
        read_only: true
        bind: {create_host_path: false}
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, sensor_io, --arm, left,
             --zenoh-config, /etc/exo/zenoh/client-sensor_io.json5]

  # ------------------------------------------------------------------ sensor_io, CAN hardware (profile hardware)
  # SocketCAN interfaces live in the host's network namespace: the container shares it
  # (network_mode: host) and reaches the router on the port it publishes on the host. Bring the buses
  # up on the host first (`ip link set can0 up type can bitrate 1000000`). For a USB-serial adapter
  # (slcan, /dev/ttyACM0) or a PCAN character device, add `devices: [/dev/ttyACM0]` instead.
  sensor-io-can-right:
    <<: [*exo-service, *realtime]
    profiles: [hardware]
    container_name: exo-sensor-io-right
    environment:
      <<: *exo-env
      EXO_REALTIME: "${EXO_REALTIME_SENSOR_IO-policy=fifo,priority=80,lock_memory=true}"
    network_mode: host
    command: [exo-sensor-io, --backend, can,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, right,
              --zenoh-config, /etc/exo/zenoh/client-sensor_io.json5,
              --connect, "${EXO_ROUTER_PROTOCOL:-tcp}/${EXO_ROUTER_ADDRESS:-127.0.0.1}:${EXO_ROUTER_PORT:-7447}"]
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-sensor_io${EXO_ARM_IDENTITY_RIGHT:-}.json5"
        target: /etc/exo/zenoh/client-sensor_io.json5
        read_only: true
        bind: {create_host_path: false}
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, sensor_io, --arm, right,
             --zenoh-config, /etc/exo/zenoh/client-sensor_io.json5,
             --connect, "${EXO_ROUTER_PROTOCOL:-tcp}/${EXO_ROUTER_ADDRESS:-127.0.0.1}:${EXO_ROUTER_PORT:-7447}"]

  sensor-io-can-left:
    <<: [*exo-service, *realtime]
    profiles: [hardware]
    container_name: exo-sensor-io-left
    environment:
      <<: *exo-env
      EXO_REALTIME: "${EXO_REALTIME_SENSOR_IO-policy=fifo,priority=80,lock_memory=true}"
    network_mode: host
    command: [exo-sensor-io, --backend, can,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, left,
              --zenoh-config, /etc/exo/zenoh/client-sensor_io.json5,
              --connect, "${EXO_ROUTER_PROTOCOL:-tcp}/${EXO_ROUTER_ADDRESS:-127.0.0.1}:${EXO_ROUTER_PORT:-7447}"]
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-sensor_io${EXO_ARM_IDENTITY_LEFT:-}.json5"
        target: /etc/exo/zenoh/client-sensor_io.json5
        read_only: true
        bind: {create_host_path: false}
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, sensor_io, --arm, left,
             --zenoh-config, /etc/exo/zenoh/client-sensor_io.json5,
             --connect, "${EXO_ROUTER_PROTOCOL:-tcp}/${EXO_ROUTER_ADDRESS:-127.0.0.1}:${EXO_ROUTER_PORT:-7447}"]

  # ------------------------------------------------------------------ control (profile composed: the default)
  # The estimator and the reference of one arm in one process (exo run, docs/architecture.md): one
  # callback chain per sensor sample, the torque still published for the recorder. Starts in hold;
  # moves nothing until `exo arm`. With the reference identity of the separate layout, the only
  # identity the router lets publish exo/{arm}/reference.
  control-right:
    <<: [*exo-service, *realtime]
    profiles: [composed]
    container_name: exo-control-right
    command: [exo, run, estimator, reference,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, right,
              --zenoh-config, /etc/exo/zenoh/client-control.json5]
    environment:
      <<: *exo-env
      EXO_REALTIME: "${EXO_REALTIME_CONTROL-policy=fifo,priority=70,lock_memory=true}"
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-control${EXO_ARM_IDENTITY_RIGHT:-}.json5"
        target: /etc/exo/zenoh/client-control.json5
        read_only: true
        bind: {create_host_path: false}
    # one process, one session: it declares the estimator's and the reference's tokens together, once
    # both are wired; the reference's is the one checked
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, reference, --arm, right,
             --zenoh-config, /etc/exo/zenoh/client-control.json5]

  control-left:
    <<: [*exo-service, *realtime]
    profiles: [composed]
    container_name: exo-control-left
    command: [exo, run, estimator, reference,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, left,
              --zenoh-config, /etc/exo/zenoh/client-control.json5]
    environment:
      <<: *exo-env
      EXO_REALTIME: "${EXO_REALTIME_CONTROL-policy=fifo,priority=70,lock_memory=true}"
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-control${EXO_ARM_IDENTITY_LEFT:-}.json5"
        target: /etc/exo/zenoh/client-control.json5
        read_only: true
        bind: {create_host_path: false}
    # one process, one session: it declares the estimator's and the reference's tokens together, once
    # both are wired; the reference's is the one checked
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, reference, --arm, left,
             --zenoh-config, /etc/exo/zenoh/client-control.json5]

  # ------------------------------------------------------------------ separate layout (profile separate)
  # The same two components as one container each (COMPOSE_PROFILES=sim,separate). reference-X
  # takes control-X's container_name: compose refuses to run both layouts for one arm.
  estimator-right:
    <<: *exo-service
    profiles: [separate]
    command: [exo-estimator,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, right,
              --zenoh-config, /etc/exo/zenoh/client-estimator.json5]
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-estimator${EXO_ARM_IDENTITY_RIGHT:-}.json5"
        target: /etc/exo/zenoh/client-estimator.json5
        read_only: true
        bind: {create_host_path: false}
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, estimator, --arm, right,
             --zenoh-config, /etc/exo/zenoh/client-estimator.json5]

  estimator-left:
    <<: *exo-service
    profiles: [separate]
    command: [exo-estimator,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, left,
              --zenoh-config, /etc/exo/zenoh/client-estimator.json5]
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-estimator${EXO_ARM_IDENTITY_LEFT:-}.json5"
        target: /etc/exo/zenoh/client-estimator.json5
        read_only: true
        bind: {create_host_path: false}
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, estimator, --arm, left,
             --zenoh-config, /etc/exo/zenoh/client-estimator.json5]

  reference-right:
    <<: *exo-service
    profiles: [separate]
    container_name: exo-control-right
    depends_on:
      router: {condition: service_healthy}
      estimator-right: {condition: service_healthy}
    command: [exo-reference,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, right,
              --zenoh-config, /etc/exo/zenoh/client-reference.json5]
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-reference${EXO_ARM_IDENTITY_RIGHT:-}.json5"
        target: /etc/exo/zenoh/client-reference.json5
        read_only: true
        bind: {create_host_path: false}
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, reference, --arm, right,
             --zenoh-config, /etc/exo/zenoh/client-reference.json5]

  reference-left:
    <<: *exo-service
    profiles: [separate]
    container_name: exo-control-left
    depends_on:
      router: {condition: service_healthy}
      estimator-left: {condition: service_healthy}
    command: [exo-reference,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, left,
              --zenoh-config, /etc/exo/zenoh/client-reference.json5]
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-reference${EXO_ARM_IDENTITY_LEFT:-}.json5"
        target: /etc/exo/zenoh/client-reference.json5
        read_only: true
        bind: {create_host_path: false}
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, reference, --arm, left,
             --zenoh-config, /etc/exo/zenoh/client-reference.json5]

  # ------------------------------------------------------------------ mirror (profile mirror)
  # One process for both arms: it reads the leader's sensors and publishes the follower's target
  # (mirror.leader in the deployment TOML, per arm). Health: its right-arm token.
  mirror:
    <<: *exo-service
    profiles: [mirror]
    command: [exo-mirror,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, both,
              --zenoh-config, /etc/exo/zenoh/client-mirror.json5]
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-mirror.json5"
        target: /etc/exo/zenoh/client-mirror.json5
        read_only: true
        bind: {create_host_path: false}
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, mirror, --arm, right,
             --zenoh-config, /etc/exo/zenoh/client-mirror.json5]

  # ------------------------------------------------------------------ recorder (every profile)
  # One process for both arms, every sample under exo/** to MCAP in the "trials" volume.
  recorder:
    <<: *exo-service
    command: [exo-recorder,
              --config, "/etc/exo/${EXO_CONFIG_FILE:-default.toml}", --arm, both,
              --zenoh-config, /etc/exo/zenoh/client-recorder.json5, --out, /trials]
    volumes:
      - type: bind
        source: "${EXO_CONFIG_DIR:-./config}/${EXO_CONFIG_FILE:-default.toml}"
        target: "/etc/exo/${EXO_CONFIG_FILE:-default.toml}"
        read_only: true
        bind: {create_host_path: false}
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-recorder.json5"
        target: /etc/exo/zenoh/client-recorder.json5
        read_only: true
        bind: {create_host_path: false}
      - type: volume
        source: trials
        target: /trials
    # time to close the file on SIGTERM
    stop_grace_period: 30s
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, recorder, --arm, right,
             --zenoh-config, /etc/exo/zenoh/client-recorder.json5]

  # ------------------------------------------------------------------ live Foxglove view (profile viewer)
  # COMPOSE_PROFILES=sim,viewer docker compose up; then Foxglove > Open connection > ws://<host>:8765
  # (docs/foxglove.md). Read-only: its identity may subscribe and declare its liveliness token, nothing
  # else. Published on the host's loopback by default: set EXO_VIEWER_BIND=0.0.0.0 to serve the lab network.
  viewer:
    <<: *exo-service
    profiles: [viewer]
    command: [exo-viewer, --arm, both, --host, 0.0.0.0, --port, "8765", --rate-hz, "30",
              --zenoh-config, /etc/exo/zenoh/client-viewer.json5]
    ports:
      - "${EXO_VIEWER_BIND:-127.0.0.1}:${EXO_VIEWER_PORT:-8765}:8765/tcp"
    volumes:
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-viewer.json5"
        target: /etc/exo/zenoh/client-viewer.json5
        read_only: true
        bind: {create_host_path: false}
    healthcheck:
      <<: *healthcheck
      test: [CMD, python, -m, exo_runtime.watchdog, check, /tmp/exo-heartbeat, --,
             exo, status, --check, viewer, --arm, right,
             --zenoh-config, /etc/exo/zenoh/client-viewer.json5]

  # ------------------------------------------------------------------ operator tools (profile tools)
  # Not started by `up`: `docker compose run --rm operator exo status | estop | arm | config ...`
  operator:
    <<: *exo-service
    profiles: [tools]
    restart: "no"
    command: [exo, status]
    environment:
      EXO_ZENOH_CONFIG: /etc/exo/zenoh/client-operator.json5
    volumes:
      - type: bind
        source: "${EXO_ZENOH_CLIENT_DIR:-./zenoh}/client-operator.json5"
        target: /etc/exo/zenoh/client-operator.json5
        read_only: true
        bind: {create_host_path: false}

volumes:
  trials: {}
