"""Ordered SQL migrations (`migrations/NNNN_name.sql`), each recorded in the database.

Datasette-style: plain numbered SQL files, applied in order, each file and its record in one
transaction, so a crash mid-migration leaves the database at the previous version.
"""
from __future__ import annotations

import re
import sqlite3
from pathlib import Path

MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"
_NAME = re.compile(r"^(\d{4})_([a-z0-9_]+)\.sql$")


class MigrationError(RuntimeError):
    """The database cannot be brought to the code's schema (named migration failed, or it is newer)."""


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


def current_version(conn: sqlite3.Connection) -> int:
    done = applied(conn)
    return max(done) if done else 0


def migrate(conn: sqlite3.Connection, directory: Path = MIGRATIONS_DIR, target: int | None = None) -> list[int]:
    """Apply every pending migration in order, each in its own transaction. Returns those applied."""
    done = set(applied(conn))
    files = available(directory)
    known = {n for n, _, _ in files}
    unknown = sorted(done - known)
    if unknown:
        raise MigrationError(
            f"the database has migrations {unknown} this code does not know; it was written by a newer "
            f"Tableside — upgrade the code or restore a backup")
    newly = []
    for number, name, path in files:
        if number in done or (target is not None and number > target):
            continue
        sql = path.read_text()
        # executescript commits first; wrap the file and its record in one explicit transaction
        # so a crash leaves either both or neither.
        try:
            conn.executescript(
                "BEGIN IMMEDIATE;\n" + sql
                + f"\nINSERT INTO schema_migrations(version, name) VALUES ({number}, '{name}');\nCOMMIT;"
            )
        except sqlite3.Error as exc:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise MigrationError(f"migration {path.name} failed: {exc}; the database is left at version "
                                 f"{max(done | set(newly), default=0)}") from exc
        newly.append(number)
    return newly
