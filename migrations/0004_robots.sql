-- Robots: geometry as the robot file (JSON), the stereo calibration (OpenCV YAML text) and the
-- device configuration (JSON, DeviceSet.from_config's shape).
CREATE TABLE robots (
  name        TEXT PRIMARY KEY,
  geometry    TEXT NOT NULL CHECK (json_valid(geometry)),
  calibration TEXT,
  devices     TEXT NOT NULL DEFAULT '{}' CHECK (json_valid(devices)),
  created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now')),
  updated_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now'))
);

-- The pose log, downsampled by the recorder (about 1 Hz per robot) and pruned to a retention.
CREATE TABLE pose_log (
  robot   TEXT NOT NULL,
  stamp   REAL NOT NULL,
  x       REAL NOT NULL,
  y       REAL NOT NULL,
  yaw     REAL NOT NULL,
  cov     TEXT NOT NULL,
  mode    TEXT,
  sources TEXT NOT NULL DEFAULT '[]',
  PRIMARY KEY (robot, stamp)
) WITHOUT ROWID;
CREATE INDEX pose_log_stamp ON pose_log(stamp);
