"""The REST and WebSocket API under /api: one router per resource."""
from fastapi import APIRouter

from backend.api import auth, maps, misc, pantry, robots, signs, tables, tags, ws

MODULES = (robots, ws, misc, auth, maps, tables, tags, pantry, signs)
api_router = APIRouter(prefix="/api")
for module in MODULES:
    api_router.include_router(module.router)
