# s2stream with Prometheus and Grafana; with the `ray` profile also a Ray cluster and a gateway
# whose window model runs in Ray Serve replicas. Nothing here has been started by the project's CI
# (no Docker engine there); `docker-compose -f docker-compose.yml config -q`, with and without
# `--profile ray`, validates it (tests/).
#
#   cp deploy/.env.example deploy/.env                   # put real tokens in it (≥ 8 characters)
#   docker compose --env-file deploy/.env up --build     # :8000 service, :9090 Prometheus, :3000 Grafana
#   docker compose --profile ray --env-file deploy/.env up --build --scale ray-worker=2
#                                                        # + :8001 Ray gateway, 127.0.0.1:8265 Ray dashboard
#
# Secrets are passed through from the environment compose runs in (the shell, or `--env-file`),
# never stored here, so `config` needs none; without them the containers refuse to start (see
# docs/ops.md, "Docker Compose"). The default service runs its model worker on its own machine;
# the `ray` profile spreads the window model over Ray Serve replicas on the `ray-worker`
# containers, which may be scaled (docs/ops.md, "Scaling out with Ray Serve").
version: "3.8"

# The `ray` profile's services share one image: the service's, with the `ray` extra.
x-ray-image: &ray-image
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      TORCH_INDEX: https://download.pytorch.org/whl/cpu
      EXTRAS: server,ray
  image: s2stream:cpu-ray
  profiles: ["ray"]
  # Ray's object store lives in /dev/shm (Docker gives 64 MB); it is capped below this size in
  # each `ray start` so Ray does not fall back to a slow store on disk.
  shm_size: "1gb"
  restart: unless-stopped

services:
  s2stream:
    build:
      context: .
      dockerfile: deploy/Dockerfile
      args:
        # CPU wheels by default; for CUDA see deploy/Dockerfile and the `gpus` note below.
        TORCH_INDEX: https://download.pytorch.org/whl/cpu
    image: s2stream:cpu
    # A non-loopback bind needs tokens: `serve` exits with an error line when none is set.
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      - S2STREAM_DATA_DIR=/var/lib/s2stream
      - S2STREAM_LOG_JSON=true
      # Passed through when set where compose runs (no value here: unset stays unset).
      - S2STREAM_INGEST_TOKEN
      - S2STREAM_SUBSCRIBE_TOKEN
      - S2STREAM_ADMIN_TOKEN
      - S2STREAM_UNTRAINED
      - S2STREAM_MAX_SESSIONS
      - S2STREAM_LOG_LEVEL
      - S2STREAM_TLS_CERTFILE
      - S2STREAM_TLS_KEYFILE
    ports:
      - "8000:8000"
    volumes:
      - s2stream-data:/var/lib/s2stream
      - ./checkpoints:/app/checkpoints:ro
    # USB/HID trackers: pass the device nodes through (find them with `s2stream devices` on the
    # host) and give the container's user read access (a udev rule on the host, see docs/ops.md):
    # devices:
    #   - /dev/hidraw0:/dev/hidraw0
    #   - /dev/ttyACM0:/dev/ttyACM0
    #   - /dev/bus/usb:/dev/bus/usb
    # NVIDIA GPU (with the CUDA image variant and the NVIDIA container toolkit):
    # deploy:
    #   resources:
    #     reservations:
    #       devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    depends_on:
      - s2stream
    environment:
      - S2STREAM_ADMIN_TOKEN
    # /metrics wants the admin token; Prometheus reads it from a file, written here from the env
    # (the container exits with this message when the token is not set).
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        : "$${S2STREAM_ADMIN_TOKEN:?S2STREAM_ADMIN_TOKEN is not set}" &&
        printf '%s' "$$S2STREAM_ADMIN_TOKEN" > /prometheus/admin_token &&
        exec /bin/prometheus --config.file=/etc/prometheus/prometheus.yml
        --storage.tsdb.path=/prometheus --storage.tsdb.retention.time=15d
    volumes:
      - ./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.0
    depends_on:
      - prometheus
    environment:
      - GF_USERS_ALLOW_SIGN_UP=false
      - GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH=/var/lib/grafana/dashboards/s2stream.json
      - GF_SECURITY_ADMIN_USER
      - GF_SECURITY_ADMIN_PASSWORD
    # Grafana would fall back to admin/admin: refuse to start without a password instead.
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        : "$${GF_SECURITY_ADMIN_PASSWORD:?GF_SECURITY_ADMIN_PASSWORD is not set}" &&
        exec /run.sh
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    restart: unless-stopped

  # --- profile `ray` (docs/ops.md, "Scaling out with Ray Serve") ---------------------------------
  # Ray's own ports stay on the compose network; only the dashboard is published, on the host's
  # loopback. Every Ray process checks RAY_AUTH_TOKEN (one shared secret for the cluster), and
  # each container refuses to start without it.
  ray-head:
    <<: *ray-image
    environment:
      - RAY_AUTH_MODE=token
      - RAY_AUTH_TOKEN
    entrypoint: ["/bin/sh", "-c"]
    # No CPUs for tasks: the head keeps the cluster's state and Serve's controller (which need
    # none), and the model replicas go to the workers.
    command:
      - >-
        : "$${RAY_AUTH_TOKEN:?RAY_AUTH_TOKEN is not set}" &&
        exec ray start --head --port=6379 --dashboard-host=0.0.0.0 --num-cpus=0
        --object-store-memory=536870912 --block
    ports:
      - "127.0.0.1:8265:8265"
    healthcheck:
      test: ["CMD", "ray", "health-check", "--address", "127.0.0.1:6379"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s

  # `--scale ray-worker=N`. Each claims RAY_WORKER_CPUS CPUs of the host (default 2): Ray counts
  # what a container says it has, so keep N × RAY_WORKER_CPUS within the cores it really has.
  # A GPU worker: the CUDA image (TORCH_INDEX, deploy/Dockerfile) and the `deploy.resources`
  # stanza of the `s2stream` service above; Ray finds the GPUs it is given.
  ray-worker:
    <<: *ray-image
    depends_on:
      ray-head:
        condition: service_healthy
    environment:
      - RAY_AUTH_MODE=token
      - RAY_AUTH_TOKEN
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        : "$${RAY_AUTH_TOKEN:?RAY_AUTH_TOKEN is not set}" &&
        exec ray start --address=ray-head:6379 --num-cpus=${RAY_WORKER_CPUS:-2}
        --object-store-memory=536870912 --block

  # The gateway (drivers, sessions, scheduler, sockets) with `S2STREAM_MODEL_BACKEND=ray`. A
  # driver given a `host:port` address needs a Ray node on its own machine, so the container
  # joins the cluster first as a node with no CPUs (no replica lands here), then serves. On the
  # host at :8001, beside the default service's :8000.
  s2stream-ray:
    <<: *ray-image
    depends_on:
      ray-head:
        condition: service_healthy
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        : "$${RAY_AUTH_TOKEN:?RAY_AUTH_TOKEN is not set}" &&
        ray start --address=ray-head:6379 --num-cpus=0 --num-gpus=0
        --object-store-memory=536870912 &&
        exec s2stream serve --host 0.0.0.0 --port 8000
    environment:
      - S2STREAM_DATA_DIR=/var/lib/s2stream
      - S2STREAM_LOG_JSON=true
      - S2STREAM_MODEL_BACKEND=ray
      - S2STREAM_RAY_ADDRESS=ray-head:6379
      - RAY_AUTH_MODE=token
      - RAY_AUTH_TOKEN
      # Passed through when set where compose runs (no value here: unset stays unset).
      - S2STREAM_INGEST_TOKEN
      - S2STREAM_SUBSCRIBE_TOKEN
      - S2STREAM_ADMIN_TOKEN
      - S2STREAM_UNTRAINED
      - S2STREAM_MAX_SESSIONS
      - S2STREAM_LOG_LEVEL
      - S2STREAM_TLS_CERTFILE
      - S2STREAM_TLS_KEYFILE
      - S2STREAM_RAY_APP
      - S2STREAM_RAY_REPLICAS
      - S2STREAM_RAY_REPLICA_CPUS
      - S2STREAM_RAY_REPLICA_GPUS
      - S2STREAM_RAY_BATCH_CALLS
      - S2STREAM_RAY_BATCH_WAIT_MS
      - S2STREAM_RAY_RETRY_S
      - S2STREAM_MODEL_RUNTIME
      - S2STREAM_MODEL_THREADS
    ports:
      - "8001:8000"
    volumes:
      - s2stream-ray-data:/var/lib/s2stream
      - ./checkpoints:/app/checkpoints:ro
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 120s

volumes:
  s2stream-data:
  prometheus-data:
  grafana-data:
  s2stream-ray-data:
