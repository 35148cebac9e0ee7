"""serve, migrate, user add/list/remove, backup, restore: running the service and its database."""
from __future__ import annotations

import logging
import sqlite3

from backend.commands import CliError, emit

DEFAULT_DB = "var/tableside.db"
log = logging.getLogger(__name__)


def _open(db_path: str):
    from backend.store.db import Database
    from backend.store.migrate import MigrationError

    try:
        db = Database(db_path)
        db.migrate()
    except (sqlite3.DatabaseError, MigrationError) as exc:
        raise CliError(f"{db_path}: {exc}") from None
    return db


def _migrate(args) -> int:
    from backend.store.db import Database
    from backend.store.migrate import MigrationError

    try:
        db = Database(args.db)
        try:
            newly = db.migrate()
            version = db.schema_version()
        finally:
            db.close()
    except (sqlite3.DatabaseError, MigrationError) as exc:
        raise CliError(f"{args.db}: {exc}") from None
    emit({"db": str(args.db), "applied": newly, "version": version}, args.json,
         f"{args.db}: applied {newly or 'nothing, up to date'} (schema version {version})")
    return 0


def _serve(args) -> int:
    import uvicorn

    from backend.app import create_app
    from backend.settings import Settings, SettingsError

    if args.config and args.sim:
        raise CliError("choose --sim or --config FILE, not both")
    try:
        settings = Settings.load(args.config, host=args.host, port=args.port, viz_port=args.viz_port, viz_host=args.viz_host,
                                 db_path=args.db, sim=True if args.sim else (False if args.config else None))
    except SettingsError as exc:
        raise CliError(str(exc)) from None
    if settings.map_file is not None:
        from backend.app import check_map_file

        try:
            check_map_file(settings.map_file)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    # Open and migrate the database here, so a damaged or foreign file is one clear line, not a traceback
    # from the app's lifespan (uvicorn's "Application startup failed").
    _open(str(settings.db_path)).close()
    from backend.api.ws_ping import PingingWebSocketProtocol

    # The WebSocket protocol that lets /api/ws ping its clients (flow control for slow ones).
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="info",
                ws=PingingWebSocketProtocol)
    return 0


def _user_add(args) -> int:
    from backend.store import users

    db = _open(args.db)
    try:
        with db.write() as conn:
            token = users.add_user(conn, args.name, args.role)
    except users.UserError as exc:
        raise CliError(str(exc)) from None
    finally:
        db.close()
    emit({"name": args.name, "role": args.role, "token": token}, args.json,
         f"created {args.role} {args.name}; token (shown once, keep it safe): {token}")
    return 0


def _user_list(args) -> int:
    from backend.store import users

    db = _open(args.db)
    try:
        with db.read() as conn:
            rows = users.list_users(conn)
    finally:
        db.close()
    emit(rows, args.json, "\n".join(f"{r['name']}\t{r['role']}\t{r['created_at']}" for r in rows) or "no users")
    return 0


def _user_remove(args) -> int:
    from backend.store import users

    db = _open(args.db)
    try:
        with db.write() as conn:
            row = conn.execute("SELECT role FROM users WHERE name = ?", (args.name,)).fetchone()
            if row is None:
                raise CliError(f"there is no user {args.name!r}")
            if row["role"] == "admin" and users.count_admins(conn) == 1 and not args.force:
                # as the API refuses: with no admin, nobody can manage users or robots over the API
                raise CliError(f"{args.name} is the last admin; add another admin first (or --force)")
            users.delete_user(conn, args.name)
    finally:
        db.close()
    emit({"removed": args.name}, args.json, f"removed {args.name}")
    return 0


def _backup(args) -> int:
    from backend.store.backup import BackupError, backup_database

    try:
        version = backup_database(args.db, args.out)
    except (BackupError, OSError) as exc:
        raise CliError(str(exc)) from None
    emit({"db": args.db, "backup": args.out, "version": version}, args.json,
         f"backed up {args.db} to {args.out} (schema version {version})")
    return 0


def _restore(args) -> int:
    from backend.store.backup import BackupError, restore_database

    try:
        applied = restore_database(args.backup, args.db)
    except (BackupError, OSError) as exc:
        raise CliError(str(exc)) from None
    emit({"db": args.db, "restored_from": str(args.backup), "applied": applied}, args.json,
         f"restored {args.db} from {args.backup}" + (f" (then applied migrations {applied})" if applied else ""))
    return 0


def register(sub) -> None:
    p = sub.add_parser("migrate", help="apply pending database migrations")
    p.add_argument("--db", default=DEFAULT_DB)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_migrate)

    p = sub.add_parser("serve", help="run the service (the simulated restaurant unless --config)")
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="HTTP port (default 8000)")
    p.add_argument("--viz-port", type=int, default=None, help="the 3D scene's port (default 8080)")
    p.add_argument("--viz-host", default=None,
                   help="the 3D scene's bind address (default 127.0.0.1 whatever --host is: viser has no login)")
    p.add_argument("--db", default=None, help=f"SQLite file (default {DEFAULT_DB})")
    p.add_argument("--sim", action="store_true", help="run the simulated restaurant (the default)")
    p.add_argument("--config", help="a configuration file for real hardware (see examples/hardware.yaml)")
    p.set_defaults(func=_serve)

    p = sub.add_parser("user", help="manage users")
    usub = p.add_subparsers(dest="user_command", metavar="ACTION")
    usub.required = True
    a = usub.add_parser("add", help="create a user and print its token once")
    a.add_argument("name")
    a.add_argument("--role", required=True, choices=["viewer", "editor", "admin"])
    a.add_argument("--db", default=DEFAULT_DB)
    a.add_argument("--json", action="store_true")
    a.set_defaults(func=_user_add)
    a = usub.add_parser("list", help="list users")
    a.add_argument("--db", default=DEFAULT_DB)
    a.add_argument("--json", action="store_true")
    a.set_defaults(func=_user_list)
    a = usub.add_parser("remove", help="remove a user")
    a.add_argument("name")
    a.add_argument("--force", action="store_true", help="remove the last admin too")
    a.add_argument("--db", default=DEFAULT_DB)
    a.add_argument("--json", action="store_true")
    a.set_defaults(func=_user_remove)

    p = sub.add_parser("backup", help="an online, consistent copy of the database")
    p.add_argument("--db", default=DEFAULT_DB)
    p.add_argument("--out", required=True)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_backup)

    p = sub.add_parser("restore", help="replace the database with a checked backup")
    p.add_argument("backup")
    p.add_argument("--db", default=DEFAULT_DB)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_restore)
