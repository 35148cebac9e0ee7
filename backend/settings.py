"""Typed settings: defaults run the simulator on an embedded SQLite file."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Settings:
    db_path: Path = Path("var/tableside.db")
    host: str = "127.0.0.1"
    port: int = 8000
    viz_port: int = 8080
    sim: bool = True
    config_file: Path | None = None
    extra: dict = field(default_factory=dict)
