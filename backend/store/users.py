"""Users, tokens and sessions. Only sha256 hashes of tokens and session ids are stored: both are
32 random bytes, so a fast hash is enough (no password-style stretching needed)."""
from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import sqlite3
import time

ROLES = ("viewer", "editor", "admin")
ROLE_RANK = {r: i for i, r in enumerate(ROLES)}


class UserError(ValueError):
    pass


def hash_secret(secret: str) -> str:
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def new_secret() -> str:
    return secrets.token_urlsafe(32)


_NAME = re.compile(r"[A-Za-z0-9._-]{1,64}")


def _check_name(name: str) -> None:
    # ASCII only, as the API's schema (str.isalnum() also takes "é名", which no login form sends)
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise UserError(f"user name {name!r} must be 1-64 ASCII letters, digits, '-', '_' or '.'")


def add_user(conn: sqlite3.Connection, name: str, role: str) -> str:
    """Create a user; returns the token (shown once, never stored)."""
    _check_name(name)
    if role not in ROLE_RANK:
        raise UserError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    if conn.execute("SELECT 1 FROM users WHERE name = ?", (name,)).fetchone():
        raise UserError(f"user {name!r} already exists")
    token = new_secret()
    conn.execute("INSERT INTO users(name, role, token_hash) VALUES (?,?,?)", (name, role, hash_secret(token)))
    return token


def list_users(conn: sqlite3.Connection) -> list[dict]:
    return [{"name": r["name"], "role": r["role"], "created_at": r["created_at"]}
            for r in conn.execute("SELECT name, role, created_at FROM users ORDER BY name")]


def delete_user(conn: sqlite3.Connection, name: str) -> bool:
    return conn.execute("DELETE FROM users WHERE name = ?", (name,)).rowcount > 0


def count_admins(conn: sqlite3.Connection) -> int:
    return conn.execute("SELECT count(*) FROM users WHERE role = 'admin'").fetchone()[0]


def user_for_token(conn: sqlite3.Connection, token: str, name: str | None = None) -> dict | None:
    digest = hash_secret(token)
    row = conn.execute("SELECT name, role, token_hash FROM users WHERE token_hash = ?", (digest,)).fetchone()
    if row is None or not hmac.compare_digest(row["token_hash"], digest):
        return None
    if name is not None and not hmac.compare_digest(row["name"].encode(), name.encode()):
        return None
    return {"name": row["name"], "role": row["role"]}


def create_session(conn: sqlite3.Connection, user_name: str, ttl_s: float) -> str:
    sid = new_secret()
    now = time.time()
    conn.execute("DELETE FROM sessions WHERE expires_at < ?", (now,))
    conn.execute("INSERT INTO sessions(id_hash, user_name, created_at, expires_at) VALUES (?,?,?,?)",
                 (hash_secret(sid), user_name, now, now + ttl_s))
    return sid


def user_for_session(conn: sqlite3.Connection, sid: str) -> dict | None:
    row = conn.execute(
        "SELECT u.name, u.role FROM sessions s JOIN users u ON u.name = s.user_name"
        " WHERE s.id_hash = ? AND s.expires_at > ?", (hash_secret(sid), time.time())).fetchone()
    return {"name": row["name"], "role": row["role"]} if row else None


def end_session(conn: sqlite3.Connection, sid: str) -> None:
    conn.execute("DELETE FROM sessions WHERE id_hash = ?", (hash_secret(sid),))
