"""Small helpers for driving the dashboard's map in the browser tests."""
from __future__ import annotations

import math
import time


def world_to_client(page, x: float, y: float) -> tuple[float, float]:
    """Map metres -> page pixels, through the dashboard's own view (so a y-flip bug shows)."""
    return tuple(page.evaluate(
        """([x, y]) => { const v = window.tableside.mapView.view; const r = document.querySelector('#map').getBoundingClientRect();
             return [r.left + v.tx + v.scale * x, r.top + v.ty - v.scale * y]; }""", [x, y]))


def element_centre(page, selector: str, timeout_s: float = 10.0) -> tuple[float, float]:
    """The page centre of the first element matching `selector`, once it is drawn.

    The map redraws its layers (replaceChildren) when the server announces a new map version,
    which can land just after a save's banner; an element measured in that instant is detached
    and has no box (CI once failed so). So measure again until the element has a box."""
    locator = page.locator(selector).first
    deadline = time.monotonic() + timeout_s
    while True:
        locator.wait_for(state="visible", timeout=timeout_s * 1000)
        box = locator.bounding_box()
        if box is not None:
            return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        assert time.monotonic() < deadline, f"{selector} is not on the page"
        page.wait_for_timeout(50)


def wait_for_settled_view(page, frames: int = 3) -> None:
    """Until the map's view (scale, offset) and its box have not changed for `frames` animation
    frames. After a save the side panel can change size; the map then re-fits itself (a
    ResizeObserver, a frame or two later), and page coordinates computed before that point at the
    wrong metres (a drag under load once landed 0.16 m short)."""
    page.evaluate("""(frames) => new Promise(resolve => {
        let last = null, same = 0;
        const tick = () => {
          const v = window.tableside.mapView.view, r = document.querySelector('#map').getBoundingClientRect();
          const key = [v.scale, v.tx, v.ty, r.left, r.top, r.width, r.height].join();
          same = key === last ? same + 1 : 0;
          last = key;
          if (same >= frames) resolve(); else requestAnimationFrame(tick);
        };
        requestAnimationFrame(tick);
      })""", frames)


def drag(page, start: tuple[float, float], end: tuple[float, float], steps: int = 12) -> None:
    page.mouse.move(*start)
    page.mouse.down()
    page.mouse.move(*end, steps=steps)
    page.mouse.up()


def wall_bounds(map_file: dict) -> tuple[float, float, float, float]:
    xs, ys = [], []
    for w in map_file.get("walls") or []:
        xs += [w[0], w[2]]
        ys += [w[1], w[3]]
    if not xs:
        xs = [t["x"] for t in map_file["tables"]]
        ys = [t["y"] for t in map_file["tables"]]
    return min(xs), min(ys), max(xs), max(ys)


def free_spot(map_file: dict, clearance: float = 0.9, avoid: list[tuple[float, float]] = ()) -> tuple[float, float]:
    """A point inside the walls at least `clearance` from every table edge, tag, the pantry and `avoid`."""
    x0, y0, x1, y1 = wall_bounds(map_file)
    pantry = map_file.get("pantry")
    best, best_d = None, -1.0
    steps = 40
    for i in range(1, steps):
        for j in range(1, steps):
            x = x0 + (x1 - x0) * i / steps
            y = y0 + (y1 - y0) * j / steps
            d = min([math.hypot(x - t["x"], y - t["y"]) - t["radius"] for t in map_file["tables"]]
                    + [math.hypot(x - g["x"], y - g["y"]) for g in map_file["tags"]]
                    + [math.hypot(x - a, y - b) for a, b in avoid]
                    + ([math.hypot(x - pantry["x"], y - pantry["y"]) - max(pantry["width"], pantry["depth"])]
                       if pantry else [])
                    + [x - x0, x1 - x, y - y0, y1 - y])
            if d > best_d:
                best, best_d = (round(x, 3), round(y, 3)), d
    assert best_d >= clearance * 0.5, f"no free spot on this map (best clearance {best_d:.2f} m)"
    return best


def open_dashboard(page, service) -> None:
    page.goto(service.base + "/")
    try:
        page.wait_for_selector("body[data-ready='1']", timeout=30000)
    except Exception as exc:
        raise AssertionError(f"the dashboard did not start; errors in the page: {getattr(page, 'js_errors', '?')}") from exc


def answer_login_dialog(page, name: str, token: str, timeout_ms: int = 30000) -> None:
    """Fill the open login dialog, log in, and wait until the page says who is logged in."""
    page.fill("#login-dialog input[name=name]", name)
    page.fill("#login-dialog input[name=token]", token)
    page.click("#login-dialog button[value=login]")
    page.wait_for_selector("#logout-button:not([hidden])", timeout=timeout_ms)


def login(page, name: str, token: str) -> None:
    page.click("#login-button")
    answer_login_dialog(page, name, token)
    # The welcome message would cover part of the panel for a few seconds (it may have gone already).
    page.evaluate("() => { document.querySelector('#banner').hidden = true; }")


def count_check_answers(page) -> None:
    """From the next navigation on, `window.__validated` counts the answers to the editor's map
    checks (POST /api/map/validate) that the page has received; it reads each right after, so a
    test can wait for an answer to have been handled instead of sleeping."""
    page.add_init_script("""
        window.__validated = 0;
        const orig = window.fetch;
        window.fetch = async (...args) => {
          const r = await orig(...args);
          if (String(args[0]).includes('/api/map/validate')) r.clone().text().then(() => { window.__validated += 1; });
          return r;
        };""")


def hold_first_check(page) -> list:
    """Hold back the page's next map check (POST /api/map/validate): the returned list gets its
    route, which the test answers when it likes (`route.fetch()`, `route.fulfill(response=...)`);
    later checks go through. For making answers arrive out of order."""
    held: list = []

    def handler(route):
        if held:
            route.continue_()
        else:
            held.append(route)

    page.route("**/api/map/validate", handler)
    return held
