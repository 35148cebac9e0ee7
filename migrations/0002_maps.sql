-- Maps are versioned: every edit writes a whole new version (rows copied), one version is
-- active, the history is kept. Metres and radians in the `map` frame (REP 103).
CREATE TABLE maps (
  version       INTEGER PRIMARY KEY AUTOINCREMENT,
  name          TEXT NOT NULL,
  sign_diameter REAL NOT NULL CHECK (sign_diameter > 0),
  based_on      INTEGER REFERENCES maps(version),
  author        TEXT,
  message       TEXT NOT NULL DEFAULT '',
  created_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now'))
);

-- Exactly one row: the active version.
CREATE TABLE map_active (
  id      INTEGER PRIMARY KEY CHECK (id = 1),
  version INTEGER NOT NULL REFERENCES maps(version)
);

CREATE TABLE map_tables (
  version       INTEGER NOT NULL REFERENCES maps(version) ON DELETE CASCADE,
  number        INTEGER NOT NULL CHECK (number >= 1),
  x             REAL NOT NULL,
  y             REAL NOT NULL,
  radius        REAL NOT NULL CHECK (radius > 0),
  sign_height   REAL NOT NULL CHECK (sign_height > 0),
  sign_yaw      REAL NOT NULL,
  sign_diameter REAL CHECK (sign_diameter IS NULL OR sign_diameter > 0),  -- NULL: the map's
  sign_colour   TEXT,                                                     -- NULL: the default ring
  PRIMARY KEY (version, number)
) WITHOUT ROWID;

CREATE TABLE map_tags (
  version INTEGER NOT NULL REFERENCES maps(version) ON DELETE CASCADE,
  uid     TEXT NOT NULL COLLATE NOCASE,
  x       REAL NOT NULL,
  y       REAL NOT NULL,
  PRIMARY KEY (version, uid)
) WITHOUT ROWID;

CREATE TABLE map_pantry (
  version INTEGER PRIMARY KEY REFERENCES maps(version) ON DELETE CASCADE,
  x       REAL NOT NULL,
  y       REAL NOT NULL,
  yaw     REAL NOT NULL,
  width   REAL NOT NULL CHECK (width > 0),
  depth   REAL NOT NULL CHECK (depth > 0)
);

-- Wall segments, in the order they were given.
CREATE TABLE map_walls (
  version INTEGER NOT NULL REFERENCES maps(version) ON DELETE CASCADE,
  seq     INTEGER NOT NULL,
  x0 REAL NOT NULL, y0 REAL NOT NULL, x1 REAL NOT NULL, y1 REAL NOT NULL,
  PRIMARY KEY (version, seq)
) WITHOUT ROWID;
