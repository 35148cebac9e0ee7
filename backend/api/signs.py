"""Printable signs: one sign, or a sheet of several with their physical diameter marked."""
from __future__ import annotations

import importlib
import math
import threading
from collections import OrderedDict

import numpy as np
from fastapi import APIRouter, Query, Response
from fastapi.concurrency import run_in_threadpool

from backend.api.deps import ApiError, DbDep, Reader
from backend.store import maps as map_repo

router = APIRouter(prefix="/signs", tags=["signs"])
SHEET_DPI = 300
# What a print shop needs: a sheet of at most 30 signs, at most an A2 page at 300 dpi (4961 x 7016 px,
# ~105 MB as BGR). Beyond that an anonymous GET could make the service allocate gigabytes.
MAX_SHEET_SIGNS = 30
MAX_SHEET_PIXELS = 4961 * 7016
CACHE_BYTES = 256 * 2 ** 20


class _SignCache:
    """Rendered signs by (number, size_px), least recently used evicted past a byte budget."""

    def __init__(self, budget_bytes: int):
        self.budget, self.used = budget_bytes, 0
        self._items: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, key: tuple[int, int], make) -> np.ndarray:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                self.hits += 1
                return self._items[key]
        img = make()
        img.setflags(write=False)          # shared between requests: nobody may draw on it
        with self._lock:
            self.misses += 1
            if key not in self._items and img.nbytes <= self.budget:
                self._items[key] = img
                self.used += img.nbytes
                while self.used > self.budget:
                    _, old = self._items.popitem(last=False)
                    self.used -= old.nbytes
        return img


_cache = _SignCache(CACHE_BYTES)


def _signs_module():
    try:
        return importlib.import_module("backend.vision.signs")
    except ImportError:
        raise ApiError(503, "the sign renderer (backend.vision.signs) is not installed in this build") from None


def _render(number: int, size_px: int) -> np.ndarray:
    signs = _signs_module()
    return _cache.get((number, size_px), lambda: signs.render_sign(number, size_px))


def _layout(numbers: list[int], diameters: dict[int, float], dpi: int) -> tuple[dict[int, int], int, int, int]:
    """(sign size px by number, cell px, columns, rows) of a sheet."""
    sizes = {n: max(32, int(round(diameters[n] / 0.0254 * dpi))) for n in numbers}
    cell = int(max(sizes.values()) * 1.15) + 80
    cols = min(len(numbers), max(1, int(math.ceil(math.sqrt(len(numbers))))))
    rows = int(math.ceil(len(numbers) / cols))
    return sizes, cell, cols, rows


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

    sizes, cell, cols, rows = _layout(numbers, diameters, dpi)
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
    # The print resolution in the file (pHYs): printed at 100 % ("actual size"), each sign comes
    # out at its diameter whatever the paper.
    return _signs_module().png_with_physical_size(buf.tobytes(), dpi / 0.0254)


def _fits(numbers: list[int], diameters: dict[int, float], dpi: int) -> bool:
    _, cell, cols, rows = _layout(numbers, diameters, dpi)
    return len(numbers) <= MAX_SHEET_SIGNS and cell * cell * cols * rows <= MAX_SHEET_PIXELS


def plan_sheets(numbers: list[int], diameters: dict[int, float], dpi: int) -> list[tuple[list[int], int]]:
    """(tables, dpi) of as few sheets as `sheet.png` will render, the tables in order (each sheet
    ≤ MAX_SHEET_SIGNS and ≤ MAX_SHEET_PIXELS): a 0.30 m sign at 300 dpi is 3543 px, so two to a
    sheet. A sign too large for one page at `dpi` gets a sheet of its own at the highest dpi
    that fits (a 2 m sign: 65 dpi)."""
    sheets: list[tuple[list[int], int]] = []
    for n in numbers:
        if sheets and sheets[-1][1] == dpi and _fits(sheets[-1][0] + [n], diameters, dpi):
            sheets[-1][0].append(n)
            continue
        d = dpi
        while d > 50 and not _fits([n], diameters, d):
            d -= 1
        sheets.append(([n], d))
    return sheets


def _sign_diameters(db) -> dict[int, float]:
    """Each table of the active map and its sign's diameter (the table's own, else the map's)."""
    with db.read() as conn:
        try:
            m = map_repo.load(conn)
        except map_repo.MapNotFound as exc:
            raise ApiError(404, str(exc)) from None
    return {t["number"]: t.get("sign_diameter") or m["sign_diameter"] for t in m["tables"]}


@router.get("/sheets", summary="The print sheets that hold every table's sign (links to sheet.png)")
def sheets(db: DbDep, _: Reader, dpi: int = Query(SHEET_DPI, ge=50, le=600, description="print resolution")) -> dict:
    known = _sign_diameters(db)
    planned = plan_sheets(sorted(known), known, dpi)
    return {"dpi": dpi, "sheets": [{"tables": group, "dpi": d,
                                    "url": f"/api/signs/sheet.png?tables={','.join(map(str, group))}&dpi={d}"}
                                   for group, d in planned]}


@router.get("/sheet.png", response_class=Response, responses={200: {"content": {"image/png": {}}}})
async def sheet_png(db: DbDep, _: Reader, tables: str | None = Query(None, description="e.g. 1,2,3; default all"),
                    dpi: int = Query(SHEET_DPI, ge=50, le=600, description="print resolution")) -> Response:
    known = _sign_diameters(db)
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
    if len(numbers) > MAX_SHEET_SIGNS:
        raise ApiError(422, f"at most {MAX_SHEET_SIGNS} signs per sheet; you asked for {len(numbers)}: split them "
                            f"with tables=1,2,3...")
    _, cell, cols, rows = _layout(numbers, known, dpi)
    if cell * cell * cols * rows > MAX_SHEET_PIXELS:
        fit = max(0, MAX_SHEET_PIXELS // (cell * cell))
        raise ApiError(422, f"that sheet would be {cols * cell} x {rows * cell} px, more than an A2 page at 300 dpi; "
                            f"at {dpi} dpi at most {fit} of these signs fit on one sheet: choose fewer tables "
                            f"(tables=...) or a lower dpi", max_signs_at_this_dpi=fit)
    data = await run_in_threadpool(_sheet, numbers, known, dpi)
    return Response(data, media_type="image/png")


@router.get("/{number}.png", response_class=Response, responses={200: {"content": {"image/png": {}}}})
async def sign_png(number: int, db: DbDep, _: Reader, size: int = Query(512, ge=32, le=4096)) -> Response:
    if not 1 <= number <= 999:
        raise ApiError(422, f"table numbers run from 1 to 999, not {number}")
    rgba = await run_in_threadpool(_render, number, size)
    try:
        diameter = _sign_diameters(db).get(number)
    except ApiError:
        diameter = None           # no map yet: the default sign
    diameter = diameter or _signs_module().DEFAULT_DIAMETER_M
    # Its physical size in the file (pHYs), as `tableside sign` writes it: printed at 100 %, the
    # table's sign comes out at the map's diameter.
    return Response(_signs_module().png_with_physical_size(_png(rgba), size / diameter), media_type="image/png")
