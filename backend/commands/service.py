"""serve, migrate: running the service and its database."""
from __future__ import annotations

import sqlite3
from pathlib import Path

from backend.commands import CliError, emit


def _migrate(args) -> int:
    from backend.store.migrate import migrate

    db = Path(args.db)
    db.parent.mkdir(parents=True, exist_ok=True)
    conn = sqlite3.connect(db)
    try:
        newly = migrate(conn)
    finally:
        conn.close()
    emit({"db": str(db), "applied": newly}, args.json, f"{db}: applied {newly or 'nothing, up to date'}")
    return 0


def _serve(args) -> int:
    import uvicorn

    from backend.app import create_app
    from backend.settings import Settings

    if args.config and args.sim:
        raise CliError("choose --sim or --config FILE, not both")
    settings = Settings(db_path=Path(args.db), host=args.host, port=args.port, viz_port=args.viz_port,
                        sim=not args.config, config_file=Path(args.config) if args.config else None)
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="info")
    return 0


def register(sub) -> None:
    p = sub.add_parser("migrate", help="apply pending database migrations")
    p.add_argument("--db", default="var/tableside.db")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_migrate)

    p = sub.add_parser("serve", help="run the service")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--viz-port", type=int, default=8080)
    p.add_argument("--db", default="var/tableside.db")
    p.add_argument("--sim", action="store_true", help="run the simulated restaurant (the default)")
    p.add_argument("--config", help="a configuration file for real hardware")
    p.set_defaults(func=_serve)
