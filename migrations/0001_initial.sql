-- Placeholder foundation schema: the service issue adds maps, tables, tags, robots, users.
CREATE TABLE IF NOT EXISTS meta (
  key   TEXT PRIMARY KEY,
  value TEXT NOT NULL
);
INSERT OR IGNORE INTO meta(key, value) VALUES ('created_by', 'tableside');
