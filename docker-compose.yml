# keyloc's two services and the web annotation form. Each runs from the one Dockerfile; each healthcheck pings.
# Several scene workers can feed one trainer: `docker compose up --scale scene=2` needs distinct host ports, so
# scale without the ports mapping (the workers reach nn by its service name).
services:
  scene:
    build: .
    command: ["python", "-m", "scene_server", "--bind", "tcp://0.0.0.0:5555", "--log-level", "INFO"]
    ports: ["5555:5555"]
    # load_mesh reads files on the scene server's side: mount the same data folder as the form
    volumes: ["./data:/data"]
    environment:
      PYOPENGL_PLATFORM: egl
      KEYLOC_THREADS: "1"
    healthcheck:
      test: ["CMD", "python", "-m", "clients.healthcheck", "tcp://127.0.0.1:5555"]
      interval: 10s
      timeout: 5s
      retries: 3
  nn:
    build: .
    command: ["python", "-m", "nn_server", "--bind", "tcp://0.0.0.0:5556", "--log-level", "INFO"]
    ports: ["5556:5556"]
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
