"""SQLite storage: connection (WAL, one writer), the migration runner, repositories."""
