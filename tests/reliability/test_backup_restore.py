"""Backup and restore never lose the live database: a backup only reads its source, and a restore
checks and migrates the backup on a scratch copy before anything is replaced (regressions: a
backup from a newer Tableside and a foreign database with a `schema_migrations` table were both
copied over the live database before they were refused; `backup` migrated the file it copied)."""
from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from reliability_helpers import dump, seed_users

from backend.store import users as user_repo
from backend.store.backup import BackupError, backup_database, check_database, restore_database
from backend.store.db import Database
from backend.store.migrate import available

ROOT = Path(__file__).resolve().parents[2]
LATEST = len(available())


def user_names(db: Path) -> list[str]:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return sorted(r[0] for r in conn.execute("SELECT name FROM users"))
    finally:
        conn.close()


def versions(db: Path) -> list[int]:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return [r[0] for r in conn.execute("SELECT version FROM schema_migrations ORDER BY version")]
    finally:
        conn.close()


@pytest.fixture
def live(tmp_path) -> Path:
    db = tmp_path / "live.db"
    seed_users(db)                      # admin1, editor1, viewer1
    return db


@pytest.fixture
def other(tmp_path) -> Path:
    """A sound Tableside backup holding a different user."""
    db = tmp_path / "other.db"
    d = Database(db)
    d.migrate()
    with d.write() as conn:
        user_repo.add_user(conn, "bob", "editor")
    d.close()
    return db


def add_future_migration(db: Path) -> None:
    conn = sqlite3.connect(db)
    conn.execute("INSERT INTO schema_migrations(version, name) VALUES (?, 'from_the_future')", (LATEST + 1,))
    conn.commit()
    conn.close()


def test_restore_replaces_the_content_with_the_backup(live, other):
    assert restore_database(other, live) == []
    assert user_names(live) == ["bob"]
    assert check_database(live) == LATEST


@pytest.mark.parametrize("make_bad", ["future", "foreign", "rails", "truncated", "garbage", "empty_schema"])
def test_a_refused_restore_leaves_the_live_database_as_it_was(live, other, tmp_path, make_bad):
    bad = tmp_path / "bad.db"
    if make_bad == "future":
        add_future_migration(other)
        bad = other
    elif make_bad == "foreign":    # some other application's database
        sqlite3.connect(bad).executescript("CREATE TABLE t(x); INSERT INTO t VALUES (1);")
    elif make_bad == "rails":      # … with a table of the same name
        sqlite3.connect(bad).executescript(
            "CREATE TABLE schema_migrations(version varchar NOT NULL PRIMARY KEY);"
            "INSERT INTO schema_migrations VALUES ('20240101000000');"
            "CREATE TABLE invoices(id integer primary key, amount real); INSERT INTO invoices VALUES (1, 9.5);")
    elif make_bad == "truncated":
        data = other.read_bytes()
        bad.write_bytes(data[:len(data) // 2])
    elif make_bad == "garbage":
        bad.write_bytes(b"SQLite format 3\x00" + os.urandom(8192))
    elif make_bad == "empty_schema":  # our table, but no migration recorded
        sqlite3.connect(bad).executescript(
            "CREATE TABLE schema_migrations(version INTEGER PRIMARY KEY, name TEXT NOT NULL, applied_at TEXT);")
    before = dump(live)
    with pytest.raises(BackupError) as err:
        restore_database(bad, live)
    if make_bad == "future":
        assert "newer Tableside" in str(err.value)
    else:
        assert "not a Tableside database" in str(err.value) or "damaged" in str(err.value)
    assert dump(live) == before
    assert not [p for p in live.parent.iterdir() if p.name.endswith(".tmp")]   # no scratch file left


def test_a_backup_at_an_older_schema_is_migrated_on_its_copy_only(live, tmp_path):
    old = tmp_path / "old.db"
    d = Database(old)
    d.migrate(target=2)
    d.close()
    assert restore_database(old, live) == list(range(3, LATEST + 1))
    assert versions(live) == list(range(1, LATEST + 1))
    assert versions(old) == [1, 2]          # the backup itself is not touched


def test_backup_copies_without_migrating_its_source(tmp_path):
    old = tmp_path / "old.db"
    d = Database(old)
    d.migrate(target=2)
    d.close()
    out = tmp_path / "bk.db"
    assert backup_database(old, out) == 2
    assert versions(old) == [1, 2] and versions(out) == [1, 2]


def test_a_database_from_a_newer_tableside_can_be_backed_up_but_not_restored(live, tmp_path):
    add_future_migration(live)
    out = tmp_path / "bk.db"
    assert backup_database(live, out) == LATEST + 1
    assert versions(out) == versions(live)
    target = tmp_path / "fresh.db"
    with pytest.raises(BackupError, match="newer Tableside"):
        restore_database(out, target)
    assert not target.exists()


def test_backup_refuses_destinations_that_would_lose_something(live, tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("not a database")
    for dest, msg in [(tmp_path, "is a directory"), (live, "the database itself"),
                      (notes, "not a database"), (tmp_path / "no" / "dir" / "b.db", "does not exist")]:
        with pytest.raises(BackupError, match=msg):
            backup_database(live, dest)
    assert notes.read_text() == "not a database"
    assert user_names(live) == ["admin1", "editor1", "viewer1"]


def test_backup_overwrites_an_older_backup_only_once_the_new_one_is_complete(live, other, tmp_path):
    out = tmp_path / "bk.db"
    backup_database(other, out)
    assert user_names(out) == ["bob"]
    backup_database(live, out)
    assert user_names(out) == ["admin1", "editor1", "viewer1"]


def test_restore_matches_the_live_databases_page_size(live, tmp_path):
    big = tmp_path / "big.db"
    conn = sqlite3.connect(big)
    conn.execute("PRAGMA page_size=8192")
    conn.execute("VACUUM")
    conn.close()
    d = Database(big)
    d.migrate()
    with d.write() as c:
        user_repo.add_user(c, "carol", "viewer")
    d.close()
    restore_database(big, live)
    assert user_names(live) == ["carol"]


def test_restore_over_a_damaged_database_replaces_it(other, tmp_path):
    damaged = tmp_path / "damaged.db"
    damaged.write_bytes(b"SQLite format 3\x00" + os.urandom(16384))
    restore_database(other, damaged)
    assert user_names(damaged) == ["bob"] and check_database(damaged) == LATEST


def test_restore_refuses_to_overwrite_a_file_that_is_not_a_database(other, tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("the week's specials")
    with pytest.raises(BackupError, match="not a database"):
        restore_database(other, notes)
    assert notes.read_text() == "the week's specials"


def test_restore_into_a_running_services_database_is_seen_by_its_connections(live, other):
    db = Database(live)                     # the service's connection pool, open throughout
    try:
        def names():
            with db.read() as conn:
                return sorted(r[0] for r in conn.execute("SELECT name FROM users"))
        assert names() == ["admin1", "editor1", "viewer1"]
        restore_database(other, live)
        assert names() == ["bob"]
        with db.write() as conn:            # and it can go on writing
            user_repo.add_user(conn, "dave", "viewer")
        assert names() == ["bob", "dave"]
    finally:
        db.close()


def test_the_cli_reports_a_refused_restore_on_stderr_and_exits_non_zero(live, other):
    add_future_migration(other)
    before = dump(live)
    proc = subprocess.run([sys.executable, "-m", "backend.cli", "restore", str(other), "--db", str(live)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "newer Tableside" in proc.stderr and "Traceback" not in proc.stderr
    assert dump(live) == before


def test_a_backup_is_one_file_even_of_a_live_wal_database(live, tmp_path):
    # A copy of a WAL database was itself WAL: reading it needed a writable directory for -shm.
    db = Database(live)                      # the service keeps it open in WAL mode
    try:
        out = tmp_path / "bk.db"
        backup_database(live, out)
    finally:
        db.close()
    assert out.read_bytes()[18:20] == b"\x01\x01"    # the header's read/write versions: rollback journal, not WAL
    assert check_database(out) == LATEST
    assert not Path(f"{out}-wal").exists() and not Path(f"{out}-shm").exists()


def test_a_stale_wal_beside_the_backup_path_is_not_replayed_onto_a_new_backup(live, other, tmp_path):
    out = tmp_path / "bk.db"
    backup_database(other, out)
    conn = sqlite3.connect(out)              # a process that had the old backup open in WAL mode...
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("CREATE TABLE leftover(x)")
    conn.commit()
    stale = Path(f"{out}-wal").read_bytes()
    conn.close()
    Path(f"{out}-wal").write_bytes(stale)    # ...and crashed, leaving its WAL behind
    backup_database(live, out)
    assert user_names(out) == ["admin1", "editor1", "viewer1"]
    c = sqlite3.connect(out)
    assert "leftover" not in {r[0] for r in c.execute("SELECT name FROM sqlite_master")}
    c.close()


def test_restore_refuses_to_overwrite_another_applications_database(other, tmp_path):
    theirs = tmp_path / "pos.db"
    sqlite3.connect(theirs).executescript("CREATE TABLE sales(id INTEGER PRIMARY KEY, total REAL);"
                                          "INSERT INTO sales VALUES (1, 99.5);")
    before = dump(theirs)
    with pytest.raises(BackupError, match="another application"):
        restore_database(other, theirs)
    assert dump(theirs) == before
    empty = tmp_path / "empty.db"
    sqlite3.connect(empty).execute("PRAGMA user_version=0")   # an SQLite file with no tables is fine
    restore_database(other, empty)
    assert user_names(empty) == ["bob"]
