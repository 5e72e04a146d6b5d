# One image for both keyloc services and the web annotation form; docker-compose.yml picks the command.
FROM python:3.11-slim-bookworm
RUN apt-get update && apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libosmesa6 make \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY requirements.lock pyproject.toml ./
# pyrender 0.1.45 is vendored in third_party/ (its PyOpenGL==3.1.0 pin forbids the 3.1.10 that EGL and OSMesa need)
RUN pip install --no-cache-dir -r requirements.lock
COPY . .
RUN pip install --no-cache-dir --no-deps -e .
ENV PYOPENGL_PLATFORM=egl PYTHONUNBUFFERED=1
