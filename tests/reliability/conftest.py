"""Reliability fixtures: a real service (create_app with its lifespan) on a real SQLite file, seeded
with the demo restaurant and one user per role."""
from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from reliability_helpers import LiveService, seed_users


@pytest.fixture
def live_service(tmp_path):
    """The service without robots (no simulator fleet): every route still answers."""
    from backend.app import create_app
    from backend.settings import Settings

    db_path = tmp_path / "tableside.db"
    tokens = seed_users(db_path)
    settings = Settings(db_path=db_path, sim=False, viz_enabled=False, seed_demo=True)
    app = create_app(settings)
    with TestClient(app) as client:
        yield LiveService(client, app, db_path, tokens)
