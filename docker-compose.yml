# keyloc's two services and the web annotation form. Each runs from the one Dockerfile; each healthcheck pings.
#
# Scale-out: every `scene` container feeds the `nn` service on its own (KEYLOC_FEED): it asks nn for frame
# indices of the open stream, renders them and sends them, so `docker compose up --scale scene=4` really adds
# four renderers to one trainer, with no endpoint list anywhere. Scaled replicas take host ports from the
# 5555-5564 range. Paths in a job (mesh, pool) are the containers' paths: keep data under ./data (= /data).
services:
  scene:
    build: .
    command: ["python", "-m", "scene_server", "--bind", "tcp://0.0.0.0:5555", "--log-level", "INFO"]
    ports: ["5555-5564:5555"]
    # load_mesh, render_pool and the feeder read and write files on the scene server's side
    volumes: ["./data:/data"]
    environment:
      PYOPENGL_PLATFORM: egl
      KEYLOC_THREADS: "1"
      KEYLOC_FEED: "tcp://nn:5556"
    depends_on:
      nn:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "clients.healthcheck", "tcp://127.0.0.1:5555"]
      interval: 10s
      timeout: 5s
      retries: 3
  nn:
    build: .
    command: ["python", "-m", "nn_server", "--bind", "tcp://0.0.0.0:5556", "--log-level", "INFO"]
    ports: ["5556:5556"]
    # pools to train from and checkpoints to write
    volumes: ["./data:/data"]
    environment:
      KEYLOC_THREADS: "1"
    healthcheck:
      test: ["CMD", "python", "-m", "clients.healthcheck", "tcp://127.0.0.1:5556"]
      interval: 10s
      timeout: 5s
      retries: 3
  annotate:
    build: .
    command: ["keyloc", "annotate", "--mesh", "/data/model.ply", "--out", "/data/keypoints.json",
              "--scene", "tcp://scene:5555", "--host", "0.0.0.0", "--port", "8765"]
    ports: ["8765:8765"]
    volumes: ["./data:/data"]
    depends_on:
      scene:
        condition: service_healthy
    environment:
      PYOPENGL_PLATFORM: egl
    healthcheck:
      test: ["CMD", "python", "-m", "clients.healthcheck", "tcp://scene:5555"]
      interval: 10s
      timeout: 5s
      retries: 3
