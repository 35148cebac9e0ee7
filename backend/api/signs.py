"""Printable signs: one sign, or a sheet of several with their physical diameter marked."""
from __future__ import annotations

import importlib
import math

import numpy as np
from fastapi import APIRouter, Query, Response
from fastapi.concurrency import run_in_threadpool

from backend.api.deps import ApiError, DbDep, Reader
from backend.store import maps as map_repo

router = APIRouter(prefix="/signs", tags=["signs"])
SHEET_DPI = 300


def _render(number: int, size_px: int) -> np.ndarray:
    try:
        signs = importlib.import_module("backend.vision.signs")
    except ImportError:
        raise ApiError(503, "the sign renderer (backend.vision.signs) is not installed in this build") from None
    return signs.render_sign(number, size_px)


def _png(rgba: np.ndarray) -> bytes:
    import cv2

    img = cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA) if rgba.ndim == 3 and rgba.shape[2] == 4 else rgba
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ApiError(500, "could not encode the sign as PNG")
    return buf.tobytes()


def _sheet(numbers: list[int], diameters: dict[int, float], dpi: int = SHEET_DPI) -> bytes:
    """A print sheet (300 dpi by default): each sign at its physical size, its number and diameter printed below."""
    import cv2

    sizes = {n: max(32, int(round(diameters[n] / 0.0254 * dpi))) for n in numbers}
    cell = int(max(sizes.values()) * 1.15) + 80
    cols = min(len(numbers), max(1, int(math.ceil(math.sqrt(len(numbers))))))
    rows = int(math.ceil(len(numbers) / cols))
    sheet = np.full((rows * cell, cols * cell, 3), 255, np.uint8)
    for i, n in enumerate(numbers):
        r, c = divmod(i, cols)
        rgba = _render(n, sizes[n]).astype(np.float32)
        s = rgba.shape[0]
        y0, x0 = r * cell + 30, c * cell + (cell - s) // 2
        alpha = rgba[..., 3:4] / 255.0
        region = sheet[y0:y0 + s, x0:x0 + s].astype(np.float32)
        bgr = rgba[..., [2, 1, 0]]
        sheet[y0:y0 + s, x0:x0 + s] = (alpha * bgr + (1 - alpha) * region).astype(np.uint8)
        label = f"table {n}  -  print at {diameters[n] * 100:.1f} cm diameter"
        scale = max(0.5, s / 1500)
        cv2.putText(sheet, label, (c * cell + 20, y0 + s + int(50 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0),
                    max(1, int(2 * scale)))
    ok, buf = cv2.imencode(".png", sheet)
    if not ok:
        raise ApiError(500, "could not encode the sheet")
    return buf.tobytes()


@router.get("/sheet.png", response_class=Response, responses={200: {"content": {"image/png": {}}}})
async def sheet_png(db: DbDep, _: Reader, tables: str | None = Query(None, description="e.g. 1,2,3; default all"),
                    dpi: int = Query(SHEET_DPI, ge=50, le=600, description="print resolution")) -> Response:
    with db.read() as conn:
        try:
            m = map_repo.load(conn)
        except map_repo.MapNotFound as exc:
            raise ApiError(404, str(exc)) from None
    known = {t["number"]: t.get("sign_diameter") or m["sign_diameter"] for t in m["tables"]}
    if tables:
        try:
            numbers = [int(s) for s in tables.split(",") if s.strip()]
        except ValueError:
            raise ApiError(422, f"tables must be numbers separated by commas, e.g. 1,2,3; got {tables!r}") from None
        missing = [n for n in numbers if n not in known]
        if missing:
            raise ApiError(404, f"no table {', '.join(map(str, missing))} in the active map")
    else:
        numbers = sorted(known)
    if not numbers:
        raise ApiError(404, "the active map has no tables")
    if len(numbers) > 60:
        raise ApiError(422, "at most 60 signs per sheet")
    if len(numbers) * (max(known[n] for n in numbers) / 0.0254 * dpi) ** 2 > 400e6:
        raise ApiError(422, "that sheet would exceed 400 megapixels; choose fewer tables or a lower dpi")
    data = await run_in_threadpool(_sheet, numbers, known, dpi)
    return Response(data, media_type="image/png")


@router.get("/{number}.png", response_class=Response, responses={200: {"content": {"image/png": {}}}})
async def sign_png(number: int, _: Reader, size: int = Query(512, ge=32, le=4096)) -> Response:
    if not 1 <= number <= 999:
        raise ApiError(422, f"table numbers run from 1 to 999, not {number}")
    rgba = await run_in_threadpool(_render, number, size)
    return Response(_png(rgba), media_type="image/png")
