# s2stream with Prometheus and Grafana. Nothing here has been started by the project's CI (no
# Docker engine there); `docker-compose -f docker-compose.yml config -q` validates it (tests/).
#
#   cp deploy/.env.example deploy/.env   # then put real tokens in it (≥ 8 characters each)
#   docker compose up --build            # service :8000, Prometheus :9090, Grafana :3000
#
# The model worker is embedded in the service process (DESIGN §10, one machine); scale-out
# replaces it with a Ray Serve deployment, which is not part of this file.
version: "3.8"

services:
  s2stream:
    build:
      context: .
      dockerfile: deploy/Dockerfile
      args:
        # CPU wheels by default; for CUDA see deploy/Dockerfile and the `gpus` note below.
        TORCH_INDEX: https://download.pytorch.org/whl/cpu
    image: s2stream:cpu
    # A non-loopback bind needs tokens: they come from deploy/.env (S2STREAM_*_TOKEN).
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    env_file: deploy/.env
    environment:
      S2STREAM_DATA_DIR: /var/lib/s2stream
      S2STREAM_LOG_JSON: "true"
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
    env_file: deploy/.env
    # /metrics wants the admin token; Prometheus reads it from a file, written here from the env.
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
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
    env_file: deploy/.env
    environment:
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/s2stream.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    restart: unless-stopped

volumes:
  s2stream-data:
  prometheus-data:
  grafana-data:
