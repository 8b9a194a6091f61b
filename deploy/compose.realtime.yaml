# Real-time limits of the control path, added to compose.yaml by the lab's hardware.env
# (COMPOSE_FILE=compose.yaml:compose.realtime.yaml; by hand: docker compose -f compose.yaml
# -f compose.realtime.yaml up). They let the unprivileged uid 10001 use SCHED_FIFO (rtprio) and
# mlockall (memlock) for the options in EXO_REALTIME_SENSOR_IO / EXO_REALTIME_CONTROL
# (docs/realtime.md). An engine that may not raise hard limits refuses to start a container that asks
# for them ("error setting rlimit"): leave this file out there, and the options are skipped with one
# log line each.
x-realtime-limits: &realtime-limits
  ulimits:
    rtprio: {soft: 98, hard: 98}
    memlock: {soft: -1, hard: -1}

services:
  sensor-io-sim-right: *realtime-limits
  sensor-io-sim-left: *realtime-limits
  sensor-io-can-right: *realtime-limits
  sensor-io-can-left: *realtime-limits
  control-right: *realtime-limits
  control-left: *realtime-limits
