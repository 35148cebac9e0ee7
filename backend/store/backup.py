"""Backups of the service database, and restoring one.

A backup is SQLite's online copy of the database, taken through a read-only connection: the
source is never migrated or otherwise written, so "back up before upgrading" keeps the old schema.
It is written to a scratch file beside the destination and renamed into place, so an earlier
backup at that path survives until the new one is complete.

A restore checks the backup (integrity, and that its recorded migrations are this code's), copies
it to a scratch file beside the target and migrates that copy. Only when all of this has worked
does the copy replace the target's content, through SQLite's backup API, which a running
service's connections see as one more transaction. Until then the target is untouched, whatever
is wrong with the backup. A target that is not a sound database (the reason for many restores)
is replaced as a file instead.
"""
from __future__ import annotations

import os
import sqlite3
from pathlib import Path

from backend.files import fsync_path
from backend.store.migrate import MigrationError, available, migrate

SQLITE_HEADER = b"SQLite format 3\x00"
_MIGRATION_COLUMNS = {"version", "name", "applied_at"}


class BackupError(RuntimeError):
    """A backup or restore that was refused; nothing was changed."""


def _is_sqlite_file(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(len(SQLITE_HEADER))
    return head == SQLITE_HEADER or head == b""   # an empty file is an empty database to SQLite


def _readonly(path: Path) -> sqlite3.Connection:
    return sqlite3.connect(f"file:{path.resolve()}?mode=ro", uri=True, timeout=30)


def check_database(path: str | Path, allow_newer: bool = False) -> int:
    """The schema version of a Tableside database file; BackupError if it is missing, damaged,
    not Tableside's, or (unless `allow_newer`) written by a newer Tableside."""
    path = Path(path)
    if not path.exists():
        raise BackupError(f"{path} does not exist")
    if path.is_dir():
        raise BackupError(f"{path} is a directory, not a database file")
    if not _is_sqlite_file(path):
        raise BackupError(f"{path} is not a Tableside database (not an SQLite file)")
    try:
        conn = _readonly(path)
        try:
            ok = conn.execute("PRAGMA integrity_check").fetchone()[0]
            if ok != "ok":
                raise BackupError(f"{path} is damaged (SQLite integrity check: {ok})")
            columns = {r[1] for r in conn.execute("PRAGMA table_info(schema_migrations)")}
            if not _MIGRATION_COLUMNS <= columns:
                raise BackupError(f"{path} is not a Tableside database (no Tableside migration record)")
            recorded = conn.execute("SELECT version, name FROM schema_migrations ORDER BY version").fetchall()
        finally:
            conn.close()
    except sqlite3.OperationalError as exc:   # locked, or a place SQLite may not write its -shm
        raise BackupError(f"cannot read {path}: {exc}") from None
    except sqlite3.DatabaseError as exc:
        raise BackupError(f"{path} is not a Tableside database: {exc}") from None
    ours = {number: name for number, name, _ in available()}
    if not recorded or recorded[0][0] != 1 or any(ours.get(v, n) != n for v, n in recorded):
        raise BackupError(f"{path} is not a Tableside database (its migrations are not Tableside's: "
                          f"{[f'{v}:{n}' for v, n in recorded[:5]]})")
    newer = [v for v, _ in recorded if v not in ours]
    if newer and not allow_newer:
        raise BackupError(f"{path} was written by a newer Tableside (migrations {newer} are unknown to this "
                          f"code): upgrade Tableside before restoring it")
    return max(v for v, _ in recorded)


def _check_destination(dest: Path, what: str) -> None:
    if dest.is_dir():
        raise BackupError(f"{dest} is a directory; give the {what} file's path")
    if not dest.parent.is_dir():
        raise BackupError(f"{dest.parent} does not exist (the {what} file's directory)")


def _scratch(beside: Path, tag: str) -> Path:
    return beside.parent / f".{beside.name}.{tag}-{os.getpid()}.tmp"


def _remove_sidecars(path: Path) -> None:
    for p in (Path(f"{path}-wal"), Path(f"{path}-shm"), Path(f"{path}-journal")):
        try:
            p.unlink()
        except FileNotFoundError:
            pass


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass
    _remove_sidecars(path)


def backup_database(src: str | Path, dest: str | Path) -> int:
    """Copy the database at `src` to `dest` (consistent, online, `src` only read). Returns the
    backup's schema version."""
    src, dest = Path(src), Path(dest)
    version = check_database(src, allow_newer=True)   # a newer schema is still worth a copy
    _check_destination(dest, "backup")
    if dest.exists():
        if dest.resolve() == src.resolve() or os.path.samefile(dest, src):
            raise BackupError(f"the backup {dest} would be the database itself")
        if not _is_sqlite_file(dest):
            raise BackupError(f"{dest} exists and is not a database: not overwriting it")
    scratch = _scratch(dest, "backup")
    _remove(scratch)
    try:
        source = _readonly(src)
        try:
            target = sqlite3.connect(scratch)
            try:
                source.backup(target)
                # A copy of a WAL database is a WAL database, which cannot even be read from a
                # read-only place (SQLite must create its -shm beside it): a backup is one file.
                target.execute("PRAGMA journal_mode=DELETE")
            finally:
                target.close()
        finally:
            source.close()
        _remove_sidecars(dest)   # a stale dest-wal would be replayed onto the new backup
        fsync_path(scratch)
        os.replace(scratch, dest)
        fsync_path(dest.parent)
    except sqlite3.Error as exc:
        raise BackupError(f"backing up {src} to {dest} failed: {exc}") from None
    finally:
        _remove(scratch)
    return version


def _sound(path: Path) -> sqlite3.Connection | None:
    """A connection to `path` if it is a sound SQLite database (else None; nothing is written)."""
    if not path.exists() or path.stat().st_size == 0 or not _is_sqlite_file(path):
        return None
    try:
        probe = _readonly(path)
        try:
            if probe.execute("PRAGMA quick_check").fetchone()[0] != "ok":
                return None
        finally:
            probe.close()
        return sqlite3.connect(path, timeout=30)
    except sqlite3.DatabaseError:
        return None


def _check_target_is_ours(target: Path) -> None:
    """A sound SQLite database at the target must be Tableside's (any version): another
    application's database is not replaced. A damaged or empty one is (that is what restores are for)."""
    live = _sound(target)
    if live is None:
        return
    try:
        tables = live.execute("SELECT count(*) FROM sqlite_master WHERE type='table'").fetchone()[0]
    finally:
        live.close()
    if tables == 0:
        return          # an empty database holds nothing to lose
    try:
        check_database(target, allow_newer=True)
    except BackupError as exc:
        if "not a Tableside database" in str(exc):
            raise BackupError(f"{target} is another application's SQLite database: not overwriting it "
                              f"(move it away, or restore to another path)") from None
        raise


def restore_database(backup: str | Path, target: str | Path) -> list[int]:
    """Replace the database at `target` by the backup, migrated to this code's schema. Returns the
    migrations applied to the backup's copy. BackupError, with `target` untouched, if anything fails
    before the replacement."""
    backup, target = Path(backup), Path(target)
    check_database(backup)
    _check_destination(target, "database")
    if target.exists() and target.resolve() == backup.resolve():
        raise BackupError(f"{backup} is the database itself")
    if target.exists() and not _is_sqlite_file(target):
        raise BackupError(f"{target} exists and is not a database: not overwriting it (move it away first)")
    _check_target_is_ours(target)
    scratch = _scratch(target, "restore")
    _remove(scratch)
    try:
        copy = sqlite3.connect(scratch)
        try:
            source = _readonly(backup)
            try:
                source.backup(copy)
            finally:
                source.close()
            applied = migrate(copy)
            live = _sound(target)
            if live is not None:
                try:
                    page = live.execute("PRAGMA page_size").fetchone()[0]
                    if copy.execute("PRAGMA page_size").fetchone()[0] != page:
                        # The backup API cannot change a WAL database's page size: match it first.
                        copy.execute("PRAGMA journal_mode=DELETE")
                        copy.execute(f"PRAGMA page_size={int(page)}")
                        copy.execute("VACUUM")
                    copy.backup(live)
                finally:
                    live.close()
                return applied
        finally:
            copy.close()
        # No sound database at the target (none yet, or a damaged one and its stale WAL): the
        # migrated copy replaces it as a file.
        _remove(target)
        fsync_path(scratch)
        os.replace(scratch, target)
        fsync_path(target.parent)
        return applied
    except MigrationError as exc:
        raise BackupError(f"{backup} cannot be brought to this code's schema: {exc}") from None
    except sqlite3.Error as exc:
        raise BackupError(f"restoring {target} from {backup} failed: {exc}") from None
    finally:
        _remove(scratch)
