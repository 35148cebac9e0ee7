"""Service fixtures: a real SQLite file, a real app (lifespan included), real users and tokens, a
real Bus fed by the test, and a stand-in fleet whose pipelines record what the service asks."""
from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from fastapi.testclient import TestClient

from backend.api.deps import get_fleet
from backend.app import create_app
from backend.settings import Settings
from backend.store import maps as map_repo
from backend.store import users as user_repo


def room_map() -> dict:
    """A 12 × 8 m room: 12 tables in three rows with aisles between, the pantry by the east wall
    with a 5 × 3 tag grid before it. Written here (not the simulator's demo) so the service tests
    stand on their own."""
    tables = []
    n = 1
    for row, y in enumerate((1.6, 4.0, 6.4)):
        for x in (1.6, 3.9, 6.2, 8.5):
            tables.append({"number": n, "x": x, "y": y, "radius": 0.45, "sign_height": 1.3,
                           "sign_yaw": math.pi / 2 if row != 1 else 0.0})
            n += 1
    tags = [{"uid": f"04a1{i:02x}{j:02x}", "x": 10.2 + 0.1 * i, "y": 3.8 + 0.1 * j} for i in range(5) for j in range(3)]
    return {"name": "test room", "sign_diameter": 0.30, "tables": tables, "tags": tags,
            "pantry": {"x": 11.4, "y": 4.0, "yaw": math.pi, "width": 1.6, "depth": 0.8},
            "walls": [[0, 0, 12, 0], [12, 0, 12, 8], [12, 8, 0, 8], [0, 8, 0, 0]]}


class FakePipeline:
    """Stands in for ENGINE's RobotPipeline at its agreed interface; records the service's calls."""

    def __init__(self, name: str):
        self.name = name
        self.maps: list[dict] = []
        self.set_poses: list[tuple] = []
        self.frame = None
        self._lock = threading.Lock()

    def update_map(self, map_file: dict) -> None:
        with self._lock:
            self.maps.append(map_file)

    def set_pose(self, x, y, yaw, cov) -> None:
        self.set_poses.append((x, y, yaw, np.asarray(cov)))

    def diagnostics(self) -> dict:
        return {"fixes": {"landmark": 3, "rfid": 1}, "last_fix": {"numbers": [4, 7], "scores": [0.91, 0.88]},
                "residuals": np.array([0.01, -0.02]), "rejected": [{"reason": "number below λ", "score": 0.42}],
                "head": {"pan": 0.3, "tilt": 0.1},
                "observations": [{"number": 4, "position": [0.1, -0.2, 2.0]}]}

    def device_health(self) -> dict:
        return {"wheels": {"connected": True, "frames": 10, "errors": 0, "last_seen": 1.0},
                "gyro": {"connected": True, "frames": 5, "errors": 0, "last_seen": 1.0}}

    def latest_frame(self):
        return self.frame


class FakeFleet:
    def __init__(self, names=("r1", "r2")):
        self.pipelines = {n: FakePipeline(n) for n in names}


def make_pose(robot="r1", stamp=100.0, x=2.0, y=3.0, yaw=0.5, mode="tracking"):
    return {"robot": robot, "stamp": stamp, "frame": "map", "x": x, "y": y, "yaw": yaw,
            "cov": [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.004], "mode": mode, "sources": ["odometry", "landmark"]}


class Service:
    def __init__(self, client: TestClient, app, fleet: FakeFleet, tokens: dict, db_path):
        self.client, self.app, self.fleet, self.tokens, self.db_path = client, app, fleet, tokens, db_path

    @property
    def runtime(self):
        return self.app.state.runtime

    @property
    def bus(self):
        return self.runtime.bus

    def auth(self, role: str) -> dict:
        return {"Authorization": f"Bearer {self.tokens[role]}"}

    def version(self) -> int:
        return int(self.client.get("/api/map").headers["etag"].strip('"'))

    def snapshot(self) -> tuple:
        """Everything stored that a refused write must leave alone."""
        import sqlite3
        conn = sqlite3.connect(self.db_path)
        try:
            return tuple(tuple(conn.execute(f"SELECT * FROM {t}").fetchall())
                         for t in ("maps", "map_active", "map_tables", "map_tags", "map_pantry", "map_walls", "users"))
        finally:
            conn.close()


def _seed_users(db_path) -> dict:
    from backend.store.db import Database

    db = Database(db_path)
    db.migrate()
    tokens = {}
    with db.write() as conn:
        for role in ("viewer", "editor", "admin"):
            tokens[role] = user_repo.add_user(conn, f"{role}1", role)
        tokens["editor2"] = user_repo.add_user(conn, "editor2", "editor")
        map_repo.save_version(conn, room_map(), author="test", message="initial")
    db.close()
    return tokens


@pytest.fixture
def service_factory(tmp_path):
    made = []

    def make(**overrides) -> Service:
        db_path = tmp_path / f"svc{len(made)}.db"
        tokens = _seed_users(db_path)
        settings = Settings(db_path=db_path, sim=False, viz_enabled=False, seed_demo=False, **overrides)
        app = create_app(settings)
        fleet = FakeFleet()
        app.dependency_overrides[get_fleet] = lambda: fleet
        client = TestClient(app)
        client.__enter__()
        svc = Service(client, app, fleet, tokens, db_path)
        made.append(svc)
        return svc

    yield make
    for svc in made:
        svc.client.__exit__(None, None, None)


@pytest.fixture
def svc(service_factory) -> Service:
    return service_factory()
