# torqued next to the arm: the controller service and the edge agent side by side.
#
#   docker compose -p torqued -f docker/compose.yaml --profile arm up -d   # a real EPOS4 arm (SocketCAN)
#   docker compose -p torqued -f docker/compose.yaml --profile sim up -d   # the same on simulated drives
#   docker compose -p torqued -f docker/compose.yaml exec edge torqued edge arm       # torque on
#   docker compose -p torqued -f docker/compose.yaml exec edge-sim torqued edge arm   # (sim)
#
# Restarts never re-arm: a restarted agent brings its drives up again and waits, disarmed, for
# `torqued edge arm`. NOT RUN where it was written (no Docker engine there); CI validates it with
# `docker-compose config` for both profiles. See docs/operations.md.

x-image: &image
  image: torqued:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile

services:
  # ---- profile "arm": a real arm --------------------------------------------------------------
  torqued:
    <<: *image
    profiles: ["arm"]
    # The agent reaches it on the Unix socket in the shared torqued-run volume
    # (/run/torqued/torqued.sock, mode 0660: both containers run as uid/gid 65532); TCP on
    # loopback stays for the health check and the CLI. See config/torqued.toml to open TCP to
    # the lab with TLS.
    network_mode: host
    command: ["serve", "--config", "/etc/torqued/torqued.toml"]
    volumes:
      - ./config/torqued.toml:/etc/torqued/torqued.toml:ro
      - torqued-data:/var/lib/torqued
      - torqued-run:/run/torqued
    restart: unless-stopped
    stop_grace_period: 10s

  edge:
    <<: *image
    profiles: ["arm"]
    # SocketCAN interfaces live in the host's network namespace.
    network_mode: host
    command: ["edge", "run", "--config", "/etc/torqued/edge.toml"]
    volumes:
      - ./config/edge.toml:/etc/torqued/edge.toml:ro
      # The server's socket ([server] url = "unix:/run/torqued/torqued.sock").
      - torqued-run:/run/torqued
    # For an slcan USB adapter (transport = "slcan-serial") instead of SocketCAN:
    # devices:
    #   - /dev/ttyACM0:/dev/ttyACM0
    # SCHED_FIFO (rt_priority) and mlockall (lock_memory); without them the agent runs on and
    # logs a warning for each.
    cap_add:
      - SYS_NICE
      - IPC_LOCK
    ulimits:
      rtprio: 99
      memlock:
        soft: -1
        hard: -1
    # Healthy = serving, so the socket exists when the agent starts (the agent retries anyway).
    depends_on:
      torqued:
        condition: service_healthy
    # Safe to restart: the agent always starts disarmed.
    restart: unless-stopped
    # SIGTERM quick-stops every drive before the agent exits.
    stop_grace_period: 10s
    healthcheck:
      test: ["CMD", "/usr/local/bin/torqued", "edge", "status", "--agent", "127.0.0.1:9310"]
      interval: 10s
      timeout: 6s
      start_period: 30s
      retries: 3

  # ---- profile "sim": the whole thing on simulated drives, anywhere -------------------------
  torqued-sim:
    <<: *image
    profiles: ["sim"]
    command: ["serve", "--config", "/etc/torqued/torqued-sim.toml"]
    volumes:
      - ./config/torqued-sim.toml:/etc/torqued/torqued-sim.toml:ro
      - torqued-sim-data:/var/lib/torqued
      # The agent's way in, as in the arm profile (its own volume: both profiles may run).
      - torqued-sim-run:/run/torqued
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:9464:9464"
    restart: unless-stopped

  edge-sim:
    <<: *image
    profiles: ["sim"]
    command: ["edge", "run", "--config", "/etc/torqued/edge-sim.toml"]
    volumes:
      - ./config/edge-sim.toml:/etc/torqued/edge-sim.toml:ro
      - torqued-sim-run:/run/torqued
    # No published port: the operator endpoint has no TLS and listens on the container's
    # loopback; operate it with `docker compose exec edge-sim torqued edge status|arm|stop`.
    depends_on:
      torqued-sim:
        condition: service_healthy
    restart: unless-stopped
    stop_grace_period: 10s
    healthcheck:
      test: ["CMD", "/usr/local/bin/torqued", "edge", "status", "--agent", "127.0.0.1:9310"]
      interval: 10s
      timeout: 6s
      start_period: 30s
      retries: 3

volumes:
  torqued-data: {}
  torqued-sim-data: {}
  # /run/torqued: the server's Unix socket, shared by server and agent (a new volume takes the
  # image's /run/torqued, owned by 65532, so the non-root server can create the socket).
  torqued-run: {}
  torqued-sim-run: {}
