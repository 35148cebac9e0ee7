"""Ordered SQL migrations (`migrations/NNNN_name.sql`), each recorded in the database."""
from __future__ import annotations

import re
import sqlite3
from pathlib import Path

MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"
_NAME = re.compile(r"^(\d{4})_([a-z0-9_]+)\.sql$")


def available(directory: Path = MIGRATIONS_DIR) -> list[tuple[int, str, Path]]:
    found = []
    for path in sorted(directory.glob("*.sql")):
        m = _NAME.match(path.name)
        if not m:
            raise ValueError(f"migration file {path.name!r} is not named NNNN_name.sql")
        found.append((int(m.group(1)), m.group(2), path))
    numbers = [n for n, _, _ in found]
    if numbers != list(range(1, len(numbers) + 1)):
        raise ValueError(f"migrations must be numbered 0001, 0002, ... without gaps; found {numbers}")
    return found


def applied(conn: sqlite3.Connection) -> list[int]:
    conn.execute(
        "CREATE TABLE IF NOT EXISTS schema_migrations ("
        " version INTEGER PRIMARY KEY, name TEXT NOT NULL,"
        " applied_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now')))"
    )
    return [row[0] for row in conn.execute("SELECT version FROM schema_migrations ORDER BY version")]


def migrate(conn: sqlite3.Connection, directory: Path = MIGRATIONS_DIR, target: int | None = None) -> list[int]:
    """Apply every pending migration in order, each in its own transaction. Returns those applied."""
    done = set(applied(conn))
    newly = []
    for number, name, path in available(directory):
        if number in done or (target is not None and number > target):
            continue
        sql = path.read_text()
        # executescript commits first; wrap the file and its record in one explicit transaction
        # so a crash leaves either both or neither.
        conn.executescript(
            "BEGIN IMMEDIATE;\n" + sql + f"\nINSERT INTO schema_migrations(version, name) VALUES ({number}, '{name}');\nCOMMIT;"
        )
        newly.append(number)
    return newly
