"""Typed settings: defaults run the simulator on an embedded SQLite file.

Sources, later wins: the defaults here, a configuration file (YAML or JSON; see
examples/hardware.yaml), environment variables `TABLESIDE_<FIELD>` (e.g. TABLESIDE_PORT=9000,
TABLESIDE_REQUIRE_LOGIN_FOR_READS=true, TABLESIDE_CORS_ORIGINS=https://a,https://b), then
explicit overrides (the CLI's flags).
"""
from __future__ import annotations

import dataclasses
import json
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml


class SettingsError(ValueError):
    pass


@dataclass
class Settings:
    db_path: Path = Path("var/tableside.db")
    host: str = "127.0.0.1"
    port: int = 8000
    viz_port: int = 8080
    # viser has no authentication: it stays on loopback even when the API serves the LAN, unless set.
    viz_host: str = "127.0.0.1"
    viz_enabled: bool = True
    # The simulated restaurant (the default), or real robots from the configuration file.
    sim: bool = True
    sim_robots: int = 2
    sim_seed: int = 0
    config_file: Path | None = None
    robots: list = field(default_factory=list)          # hardware robots from the config file
    map_file: Path | None = None                        # imported when the database has no map
    seed_demo: bool = True                              # an empty database gets the demo restaurant
    # Security: reads are open on the configured network unless this is set.
    require_login_for_reads: bool = False
    cors_origins: list = field(default_factory=list)    # closed by default
    session_ttl_s: float = 12 * 3600.0
    cookie_secure: bool = False                         # set true behind TLS
    # Failed logins per client address and per user name: a burst, then one per login_refill_s.
    login_burst: int = 5
    login_refill_s: float = 12.0
    # The pose log: downsampled per robot, bounded retention.
    pose_log_rate_hz: float = 1.0
    pose_log_retention_s: float = 7 * 24 * 3600.0
    viz_rate_hz: float = 30.0
    # WebSocket pacing: batches per second per client by default, and the most a client may ask for
    # (?rate=). Flow control (a batch, then the client's pong) is switched off only to measure what it buys.
    ws_rate_hz: float = 20.0
    ws_max_rate_hz: float = 62.5
    ws_flow_control: bool = True
    max_body_bytes: int = 8 * 2 ** 20                   # larger request bodies are answered 413
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.max_body_bytes, bool) or not isinstance(self.max_body_bytes, int) or self.max_body_bytes < 2 ** 16:
            raise SettingsError(f"max_body_bytes must be at least 65536 (a map is about 200 kB); got {self.max_body_bytes!r}")
        for name in ("port", "viz_port"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 65535:
                # uvicorn would take 99999 as 99999 − 65536 and say it listens on 99999
                raise SettingsError(f"{name} must be a TCP port, 1-65535; got {value!r}")
        if not (0 < self.ws_max_rate_hz <= 1000 and 0 < self.ws_rate_hz <= self.ws_max_rate_hz):
            raise SettingsError(f"ws_rate_hz ({self.ws_rate_hz}) must be above 0 and at most ws_max_rate_hz "
                                f"({self.ws_max_rate_hz}, itself at most 1000)")

    @classmethod
    def load(cls, config_file: str | Path | None = None, env: Mapping[str, str] | None = None,
             **overrides: Any) -> "Settings":
        values: dict[str, Any] = {}
        if config_file is not None:
            values.update(_read_config(Path(config_file)))
            values["config_file"] = Path(config_file)
            values.setdefault("sim", False)
        env = os.environ if env is None else env
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            key = "TABLESIDE_" + f.name.upper()
            if key in env:
                values[f.name] = _from_env(f.name, hints[f.name], env[key])
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls.from_dict(values)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "Settings":
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise SettingsError(f"unknown setting(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
        kwargs = {k: _coerce(k, hints[k], v) for k, v in values.items()}
        return cls(**kwargs)


def _read_config(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as exc:
        raise SettingsError(f"cannot read configuration {path}: {exc.strerror}") from None
    try:
        doc = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise SettingsError(f"{path} is not valid {'JSON' if path.suffix == '.json' else 'YAML'}: {exc}") from None
    if not isinstance(doc, dict):
        raise SettingsError(f"{path}: the configuration must be a mapping with 'service', 'robots' and 'map'")
    unknown = sorted(str(k) for k in doc if k not in ("service", "robots", "map"))
    if unknown:   # a misspelt section ("servce:") would otherwise be ignored without a word
        raise SettingsError(f"{path}: unknown section(s) {', '.join(unknown)}; known: map, robots, service")
    out = dict(doc.get("service") or {})
    if "db" in out:
        out["db_path"] = out.pop("db")
    base = path.parent
    if "db_path" in out and not Path(out["db_path"]).is_absolute():
        out["db_path"] = base / out["db_path"]
    robots = doc.get("robots") or []
    if not isinstance(robots, list):
        raise SettingsError(f"{path}: 'robots' must be a list")
    for r in robots:
        if not isinstance(r, dict) or not r.get("name"):
            raise SettingsError(f"{path}: every robot needs a 'name'")
        r["_base"] = str(base)   # relative robot/calibration files are relative to the config
    out["robots"] = robots
    if doc.get("map"):
        out["map_file"] = base / doc["map"]
    return out


def _from_env(name: str, hint: Any, raw: str) -> Any:
    origin = typing.get_origin(hint)
    if hint is list or origin is list:
        return [s.strip() for s in raw.split(",") if s.strip()]
    return raw


def _coerce(name: str, hint: Any, value: Any) -> Any:
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    base = args[0] if typing.get_origin(hint) in (typing.Union, getattr(__import__("types"), "UnionType", None)) and args else hint
    if value is None:
        return None
    try:
        if base is bool:
            if isinstance(value, str):
                low = value.strip().lower()
                if low not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                    raise ValueError
                return low in ("1", "true", "yes", "on")
            return bool(value)
        if base in (int, float, str):
            return base(value)
        if base is Path:
            return Path(value)
        if base in (list, dict) and not isinstance(value, base):
            raise ValueError
    except (TypeError, ValueError):
        raise SettingsError(f"setting {name}: {value!r} is not a valid {getattr(base, '__name__', base)}") from None
    return value
