# Tableside with Docker Compose. Two ways to run it (docs/deploy.md explains both):
#
#   docker compose up -d                      # the simulated restaurant, nothing to plug in
#   docker compose --profile hardware up -d tableside-hardware   # real robots: serial devices, cameras
#
# Host-specific values come from the environment or a `.env` file next to this one
# (device paths, ports); every one has a default so `docker compose config` always works.

x-tableside: &tableside
  build: .
  image: tableside:latest
  restart: unless-stopped
  environment:
    TABLESIDE_DB: /data/tableside.db
    # Reads (the live map) are open on the restaurant network; set true to require a login.
    TABLESIDE_REQUIRE_LOGIN_FOR_READS: "${TABLESIDE_REQUIRE_LOGIN_FOR_READS:-false}"
    # Set true when the dashboard is served behind TLS (the session cookie is then Secure).
    TABLESIDE_COOKIE_SECURE: "${TABLESIDE_COOKIE_SECURE:-false}"
  volumes:
    # The database (maps and their versions, users, pose log) survives container rebuilds.
    - tableside-data:/data
  healthcheck:
    test: ["CMD", "/app/.venv/bin/python", "-c",
           "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=4).status == 200 else 1)"]
    interval: 15s
    timeout: 5s
    start_period: 40s
    retries: 3
  stop_grace_period: 20s   # lets the service close the serial ports and finish the last write

services:
  # The simulated restaurant (two robots, demo map): the default.
  tableside:
    <<: *tableside
    command: ["serve", "--sim", "--host", "0.0.0.0", "--port", "8000", "--viz-port", "8080",
              "--db", "/data/tableside.db"]
    ports:
      - "${TABLESIDE_PORT:-8000}:8000"
      # viser has no login: by default the 3D view is reachable from this host only.
      # Set TABLESIDE_VIZ_PUBLISH=0.0.0.0 to show it on the tablets too.
      - "${TABLESIDE_VIZ_PUBLISH:-127.0.0.1}:${TABLESIDE_VIZ_PORT:-8080}:8080"

  # Real hardware: the robot's serial devices and stereo camera mapped into the container under
  # stable names, which config/hardware.yaml refers to. Use /dev/serial/by-id/... paths on the
  # host so a replug or reboot does not swap two USB adapters.
  tableside-hardware:
    <<: *tableside
    profiles: ["hardware"]
    command: ["serve", "--config", "/config/hardware.yaml", "--host", "0.0.0.0", "--port", "8000",
              "--viz-port", "8080", "--db", "/data/tableside.db"]
    ports:
      - "${TABLESIDE_PORT:-8000}:8000"
      - "${TABLESIDE_VIZ_PUBLISH:-127.0.0.1}:${TABLESIDE_VIZ_PORT:-8080}:8080"
    volumes:
      - tableside-data:/data
      # hardware.yaml, robot.json, calib.yaml (and map.json for a first start), read-only.
      - ./config:/config:ro
    devices:
      - "${RFID_LEFT:-/dev/ttyUSB0}:/dev/tableside/rfid-left"       # PN532 reader, left antenna
      - "${RFID_MIDDLE:-/dev/ttyUSB1}:/dev/tableside/rfid-middle"   # PN532 reader, middle antenna
      - "${RFID_RIGHT:-/dev/ttyUSB2}:/dev/tableside/rfid-right"     # PN532 reader, right antenna
      - "${WHEELS:-/dev/ttyACM0}:/dev/tableside/wheels"             # RoboClaw motor controller (encoders)
      - "${GYRO:-/dev/ttyUSB3}:/dev/tableside/gyro"                 # BNO055 in UART mode
      - "${HEAD:-/dev/ttyUSB4}:/dev/tableside/head"                 # Dynamixel pan/tilt head (U2D2)
      - "${CAMERA_LEFT:-/dev/video0}:/dev/video0"                   # stereo camera (one UVC device, or left)
      - "${CAMERA_RIGHT:-/dev/video2}:/dev/video2"                  # right camera when there are two
    group_add: ["dialout", "video"]

volumes:
  tableside-data: {}
