# Tableside on real robots: `tableside serve --config examples/hardware.yaml`
#
# Every length is in metres, every angle in radians, in the frames of DESIGN.md
# (REP 103: x forward, y left, z up on the robot; `map` for the restaurant).
# Relative paths are relative to this file. Any `service` key can be overridden by an
# environment variable TABLESIDE_<KEY> (e.g. TABLESIDE_PORT=9000) or by serve's flags.

service:
  host: 127.0.0.1          # bind address of the API and dashboard; 0.0.0.0 to serve the whole LAN
  port: 8000               # HTTP port of the API and dashboard
  viz_port: 8080           # the viser 3D scene (read-only, no authentication: keep it on a trusted network)
  viz_host: 127.0.0.1      # bind address of the 3D scene; it has no login, so it stays on loopback even when
                           # host is 0.0.0.0 -- set 0.0.0.0 only on a network where anyone may watch the robots
  viz_enabled: true
  db: ../var/tableside.db  # the SQLite file (maps, users, robots, pose log)
  require_login_for_reads: false   # true: staff must log in even to look at the map
  cors_origins: []         # other web origins allowed to call the API; empty = closed
  cookie_secure: false     # true when served behind TLS, so the session cookie is never sent in clear
  session_ttl_s: 43200     # a dashboard login lasts 12 h
  pose_log_rate_hz: 1.0    # poses kept in the history per robot per second
  pose_log_retention_s: 604800   # history kept for 7 days

# The restaurant's map, imported only when the database has none yet (afterwards edit it in the
# dashboard or with PUT /api/map). The map-file format of DESIGN.md, plus optional "walls".
# With robots configured and no map, the service starts, says so in /api/health, and waits for an
# import (PUT /api/map); the demo restaurant is only ever seeded for the simulator.
# map: restaurant/map.json

robots:
  - name: waiter-1
    # Geometry as DESIGN.md's robot file: wheels, the three floor RFID readers, the stereo head.
    # Either point at a robot.json (robot_file: robot-1/robot.json) or write it inline:
    geometry:
      wheel_radius: 0.0635          # m, measured loaded (a worn tyre is smaller than its label)
      wheel_base: 0.392             # m, between the wheels' contact lines
      ticks_per_rev: 2048           # encoder counts per wheel revolution after the gearbox
      rfid_readers:                 # antenna centres in base_link (paper §3.2: l1, l2, d)
        left:   [0.11951,  0.045]
        middle: [0.14951,  0.0]
        right:  [0.11951, -0.045]
      head:
        base_to_pan: [0.0, 0.0, 1.12]     # pan axis above the robot centre
        pan_to_camera: [0.05, 0.06, 0.05] # left camera 6 cm off the head axis (paper §2.3)
      calibration: robot-1/calib.yaml
    # OpenCV FileStorage YAML from cv2.stereoCalibrate (tableside calibrate writes it).
    calibration: robot-1/calib.yaml
    # drivers.devices.DeviceSet.from_config: every device a pyserial URL
    # (/dev/ttyUSB0, /dev/serial/by-id/..., or socket://host:port through a serial server).
    # Prefer /dev/serial/by-id/ paths: ttyUSB numbers change when cables are replugged.
    devices:
      rfid:                          # three PN532 readers under the robot, floor-facing
        left:   /dev/serial/by-id/usb-FTDI_PN532_left-if00-port0
        middle: /dev/serial/by-id/usb-FTDI_PN532_middle-if00-port0
        right:  /dev/serial/by-id/usb-FTDI_PN532_right-if00-port0
        map_id: 4660                 # the restaurant's 16-bit id written in each tag (drivers.tag_format.map_id_for(map name),
                                     # what tableside tag-write uses); a tag from another restaurant is rejected
        map_bounds: [0.0, 0.0, 10.0, 8.0]   # x0, y0, x1, y1: a tag claiming a place outside is rejected
      wheels:                        # RoboClaw motor controller, packet serial
        url: /dev/serial/by-id/usb-Basicmicro_RoboClaw-if00
        address: 128                 # 0x80, the controller's packet-serial address
      gyro:                          # BNO055 in UART mode
        url: /dev/serial/by-id/usb-Adafruit_BNO055-if00-port0
      head:                          # pan/tilt servos (Dynamixel protocol 2.0)
        url: /dev/serial/by-id/usb-ROBOTIS_U2D2-if00-port0
      camera:                        # the stereo pair
        kind: uvc                    # one UVC device giving left|right side by side in one frame (or: dual, below)
        device: /dev/video0
        width: 1024                  # the full side-by-side width; each eye is half
        height: 384
        fps: 10                      # what the camera is asked for
        rate_hz: 10                  # frames handed to vision; it runs off the pose thread, 10 Hz is plenty

  - name: waiter-2
    robot_file: robot-2/robot.json   # same keys as `geometry` above, in its own file
    calibration: robot-2/calib.yaml
    devices:
      rfid: {left: /dev/ttyUSB4, middle: /dev/ttyUSB5, right: /dev/ttyUSB6, map_id: 4660,
             map_bounds: [0.0, 0.0, 10.0, 8.0]}
      wheels: {url: "socket://192.168.1.42:4001", address: 128}   # through a serial-to-Ethernet server
      gyro: {url: /dev/ttyUSB7}
      head: {url: /dev/ttyUSB8}
      camera: {kind: dual, left: /dev/video2, right: /dev/video4, width: 512, height: 384, fps: 10}
