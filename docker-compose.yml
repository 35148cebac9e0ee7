# Placeholder: the dashboard issue completes it (devices, camera, health check).
services:
  tableside:
    build: .
    command: [".venv/bin/tableside", "serve", "--sim", "--host", "0.0.0.0", "--db", "/data/tableside.db"]
    ports: ["8000:8000"]
    volumes: ["tableside-data:/data"]
volumes:
  tableside-data: {}
