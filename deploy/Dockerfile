# The s2stream service image (REST + WebSockets + the embedded model worker); built with the
# `ray` extra, also the image of the Ray head and worker nodes.
#
# CPU by default. CUDA variant: build with
#   --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu126
# (the CUDA wheels bundle their runtime libraries; the host needs the NVIDIA driver and the
# NVIDIA container toolkit, and the compose service the `gpus`/`deploy.resources` stanza).
#
# EXTRAS: the package extras installed (default `server`). `--build-arg EXTRAS=server,ray` adds
# Ray Serve, for the gateway with `S2STREAM_MODEL_BACKEND=ray` and for the Ray head and worker
# containers (the `ray` profile of docker-compose.yml). Ray keeps its object store in /dev/shm,
# which Docker sizes at 64 MB: give those containers more (compose `shm_size`, `docker run
# --shm-size`) and start Ray with an `--object-store-memory` below it, else Ray falls back to a
# store on disk.
# Not built by the project's CI (no Docker engine there).
FROM python:3.11-slim

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG EXTRAS=server
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1

# libusb for pyusb, libhidapi for the hidraw backend of hidapi (USB/HID trackers).
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libhidapi-hidraw0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# torch first, from the chosen wheel index, so the project's pin resolves to that build.
COPY pyproject.toml README.md LICENSE ./
RUN pip install --index-url "${TORCH_INDEX}" "torch==2.13.0"
COPY service ./service
COPY drivers ./drivers
COPY model ./model
COPY replay ./replay
COPY assets ./assets
# Editable: the service finds assets/ and checkpoints/ next to its sources (/app). Double quotes:
# the shell expands ${EXTRAS}.
RUN pip install -e ".[${EXTRAS}]" && mkdir -p /app/checkpoints /var/lib/s2stream \
    && useradd --system --uid 10001 --home-dir /var/lib/s2stream s2stream \
    && chown s2stream /var/lib/s2stream

USER s2stream
ENV S2STREAM_DATA_DIR=/var/lib/s2stream
EXPOSE 8000
ENTRYPOINT ["s2stream"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
