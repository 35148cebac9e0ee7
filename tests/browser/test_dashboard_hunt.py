"""The dashboard problems a UI tester found (unsaved drafts, merges, stale views, wording), each
checked in a real headless Chromium against the real service.

Each test reads the current map over REST first, so the order of the tests does not matter.
"""
from __future__ import annotations

import re
import time

import pytest

from dashboard_helpers import (answer_login_dialog, count_check_answers, element_centre, free_spot, hold_first_check,
                               login, open_dashboard, wait_for_settled_view, wall_bounds, world_to_client)

pytestmark = pytest.mark.browser


def active_map(service) -> dict:
    return service.get("/api/map")


def start_editing(page, service, who="ed"):
    open_dashboard(page, service)
    login(page, who, service.tokens[who])
    page.click("#edit-toggle")
    page.wait_for_selector("#edit-tools:not([hidden])")
    wait_for_settled_view(page)


def select_table(page, number):
    page.click(f"#map .table[data-number='{number}'] .table-top")
    form = page.locator(f"#selection-form form[data-table='{number}']")
    form.wait_for()
    return form


def banner_title(page) -> str:
    return page.text_content("#banner-title") or ""


def apply_a_radius_change(page, service) -> None:
    """Start editing and apply a 2 cm larger radius to the first table: an unsaved draft."""
    t = active_map(service)["tables"][0]
    start_editing(page, service)
    form = select_table(page, t["number"])
    form.locator("input[name=radius]").fill(str(round(t["radius"] + 0.02, 2)))
    form.locator("button[type=submit]").click()
    page.wait_for_selector("#draft-status:has-text('Unsaved')")


def test_reloading_with_an_unsaved_draft_asks_first(page, service):
    # A tester applied a change and reloaded: no prompt, and the draft was gone.
    apply_a_radius_change(page, service)
    dialogs = []

    def on_dialog(d):
        dialogs.append(d.type)
        d.accept()   # leave anyway: the reload goes on

    page.on("dialog", on_dialog)
    page.reload()
    page.wait_for_selector("body[data-ready='1']", timeout=30000)
    assert dialogs == ["beforeunload"]


def test_no_prompt_once_the_draft_is_back_to_the_saved_map(page, service):
    apply_a_radius_change(page, service)
    page.click("#undo")
    page.wait_for_selector("#draft-status:has-text('No changes')")
    dialogs = []
    page.on("dialog", lambda d: (dialogs.append(d.type), d.accept()))
    page.reload()
    page.wait_for_selector("body[data-ready='1']", timeout=30000)
    assert dialogs == []


def save_and_wait(page) -> str:
    page.evaluate("() => { document.querySelector('#banner-title').textContent = ''; }")
    page.click("#save")
    page.wait_for_function("() => /Saved as version|Not saved|not a number|radius|number/.test(document.querySelector('#banner-title').textContent)",
                           timeout=30000)
    return banner_title(page)


def test_a_typed_value_not_applied_is_saved_not_dropped(page, service):
    # A tester typed a radius and pressed Save without Apply: "Saved", yet the server kept the old
    # radius while the form went on showing the typed one.
    m = active_map(service)
    t = m["tables"][1]
    new_r = round(t["radius"] - 0.03, 2)
    count_check_answers(page)
    held = hold_first_check(page)
    start_editing(page, service)
    form = select_table(page, t["number"])       # a map check goes out: held until the value is typed
    form.locator("input[name=radius]").fill(str(new_r))
    deadline = time.monotonic() + 30
    while not held:
        assert time.monotonic() < deadline, "the map check never went out"
        page.wait_for_timeout(50)
    held[0].continue_()
    page.wait_for_function("() => window.__validated >= 1", timeout=30000)   # its answer re-rendered the draft
    assert page.is_enabled("#save"), "a typed value is an edit that can be saved"
    assert save_and_wait(page).startswith("Saved"), page.text_content("#banner")
    saved = next(x for x in active_map(service)["tables"] if x["number"] == t["number"])
    assert saved["radius"] == pytest.approx(new_r)
    shown = float(page.locator(f"#selection-form form[data-table='{t['number']}'] input[name=radius]").input_value())
    assert shown == pytest.approx(saved["radius"])


def test_picking_another_table_applies_the_typed_value_or_stays(page, service):
    m = active_map(service)
    t, other = m["tables"][2], m["tables"][3]
    start_editing(page, service)
    form = select_table(page, t["number"])
    form.locator("input[name=sign_height]").fill(str(round(t["sign_height"] + 0.07, 2)))
    select_table(page, other["number"])
    draft = page.evaluate(f"() => window.tableside.state.draft.table({t['number']})")
    assert draft["sign_height"] == pytest.approx(t["sign_height"] + 0.07), "the typed value went into the draft"
    # A value that cannot be applied keeps the form (and its message) instead of vanishing.
    form = page.locator(f"#selection-form form[data-table='{other['number']}']")
    form.locator("input[name=x]").fill("")
    page.click(f"#map .table[data-number='{t['number']}'] .table-top")
    page.wait_for_function("() => /not a number/.test(document.querySelector('#banner-title').textContent)")
    assert page.locator(f"#selection-form form[data-table='{other['number']}']").count() == 1
    assert page.evaluate("() => window.tableside.state.selected.id") == other["number"]
    # Save refuses too, and nothing is stored.
    before = active_map(service)["version"]
    page.click("#save")
    page.wait_for_function("() => /not a number/.test(document.querySelector('#banner-title').textContent)")
    assert active_map(service)["version"] == before


REBASE_JS = """async ([base, edit, theirs]) => {
    const { MapDraft } = await import('/js/editor.js');
    const d = new MapDraft(base);
    for (const [op, ...args] of edit) d[op](...args);
    const out = d.rebase(theirs);
    return { ...out, map: d.map, version: d.version };
}"""


def table(n, x, y, **kw):
    return {"number": n, "x": x, "y": y, "radius": 0.4, "sign_height": 1.3, "sign_yaw": 0, **kw}


def test_carrying_changes_over_keeps_the_other_editors_fields_and_new_table(page, service):
    # A tester's "Put my changes on their map": both editors added a table 15 and both edited
    # table 5 (radius here, sign height there). The result kept only his table 15 and put the
    # other editor's sign height back.
    open_dashboard(page, service)
    base = {"version": 1, "tables": [table(n, n, 1) for n in range(1, 15)], "tags": [], "pantry": None}
    theirs = {**base, "version": 2, "tables": [table(n, n, 1, **({"sign_height": 1.5} if n == 5 else {})) for n in range(1, 15)]
              + [table(15, 7.65, 2.35)]}
    edit = [["updateTable", 5, {"radius": 0.5}], ["addTable", 2.35, 2.35]]
    out = page.evaluate(REBASE_JS, [base, edit, theirs])
    tables = {t["number"]: t for t in out["map"]["tables"]}
    assert out["version"] == 2
    assert tables[5]["radius"] == 0.5 and tables[5]["sign_height"] == 1.5, "both edits of table 5 are kept"
    assert (tables[15]["x"], tables[15]["y"]) == (7.65, 2.35), "their new table 15 stays"
    mine = [t for n, t in tables.items() if n > 15]
    assert len(mine) == 1 and (mine[0]["x"], mine[0]["y"]) == (2.35, 2.35), "mine is renumbered, not dropped"
    assert out["conflicts"] == []
    assert out["notes"] == [f"Your new table 15 is now table {mine[0]['number']}: they added a table 15 too."]


def test_carrying_changes_over_lists_a_field_both_changed(page, service):
    open_dashboard(page, service)
    base = {"version": 1, "tables": [table(5, 1, 1), table(6, 3, 1)], "tags": [], "pantry": None}
    theirs = {**base, "version": 2, "tables": [table(5, 1, 1, radius=0.55), table(6, 3, 1, sign_height=1.1)]}
    edit = [["updateTable", 5, {"radius": 0.45}], ["deleteTable", 6]]
    out = page.evaluate(REBASE_JS, [base, edit, theirs])
    tables = {t["number"]: t for t in out["map"]["tables"]}
    assert tables[5]["radius"] == 0.45
    assert 6 in tables and tables[6]["sign_height"] == 1.1, "a table they changed is not deleted silently"
    assert len(out["conflicts"]) == 2
    assert out["conflicts"][0].startswith("table 5 radius: yours 0.45 m, theirs 0.55 m")
    assert out["conflicts"][1].startswith("table 6: you removed it, they changed it")


def test_put_my_changes_on_their_map_saves_both_editors_work(page, service):
    m = active_map(service)
    t = m["tables"][4]
    spot_mine = free_spot(m)
    spot_theirs = free_spot(m, avoid=[spot_mine])
    start_editing(page, service)
    form = select_table(page, t["number"])
    form.locator("input[name=radius]").fill(str(round(t["radius"] - 0.04, 2)))
    form.locator("button[type=submit]").click()
    page.wait_for_selector("#draft-status:has-text('Unsaved')")
    mine_no = page.evaluate("([x, y]) => window.tableside.state.draft.addTable(x, y).number", list(spot_mine))
    # The other editor saves first: a table with the same number, and another field of the same table.
    other = {k: v for k, v in m.items() if k != "version"}
    other["tables"] = [dict(x, sign_height=round(x["sign_height"] + 0.1, 2)) if x["number"] == t["number"] else x
                       for x in m["tables"]] + [table(mine_no, *spot_theirs)]
    status, _, body = service.request("PUT", "/api/map", {**other, "message": "the other editor"}, token=service.tokens["ed"],
                                      headers={"If-Match": f'"{m["version"]}"'})
    assert status == 200, body
    page.wait_for_selector("#rebase:not([hidden])", timeout=30000)
    page.click("#rebase")
    page.wait_for_function("() => /now on version/.test(document.querySelector('#banner-title').textContent)")
    assert f"is now table" in page.text_content("#banner")
    assert save_and_wait(page).startswith("Saved"), page.text_content("#banner")
    final = {x["number"]: x for x in active_map(service)["tables"]}
    assert final[t["number"]]["radius"] == pytest.approx(t["radius"] - 0.04)
    assert final[t["number"]]["sign_height"] == pytest.approx(t["sign_height"] + 0.1)
    assert (final[mine_no]["x"], final[mine_no]["y"]) == pytest.approx(spot_theirs), "their new table is kept"
    assert any((x["x"], x["y"]) == pytest.approx(spot_mine) and n != mine_no for n, x in final.items()), \
        "mine is saved under another number"


# From the next navigation on, the page's WebSocket drops map announcements while
# `window.__dropMap` is set and counts them in `window.__droppedMap`: a change the page cannot hear
# of, as while the socket is down (a restart, a restore, a network gap).
DROP_MAP_MESSAGES = """
    window.__dropMap = false; window.__droppedMap = 0;
    const Orig = window.WebSocket;
    window.WebSocket = class extends Orig {
      set onmessage(fn) {
        super.onmessage = (ev) => {
          let type = null;
          try { type = JSON.parse(ev.data).type; } catch {}
          if (window.__dropMap && type === 'map') { window.__droppedMap += 1; return; }
          fn(ev);
        };
      }
    };"""


def test_after_a_reconnect_the_page_reads_the_map_again(page, service):
    # A tester restored a backup while the page was open: after the restart it said "Live" and
    # went on showing the restored-away version, because map changes come only as stream messages.
    m = active_map(service)
    t = m["tables"][5]
    page.add_init_script(DROP_MAP_MESSAGES)
    open_dashboard(page, service)
    page.wait_for_function("v => document.body.dataset.mapVersion === String(v)", arg=m["version"])
    page.evaluate("() => { window.__dropMap = true; }")
    status, _, _ = service.request("PATCH", f"/api/tables/{t['number']}", {"sign_height": round(t["sign_height"] + 0.05, 2)},
                                   token=service.tokens["ed"], headers={"If-Match": f'"{m["version"]}"'})
    assert status == 200
    page.wait_for_function("() => window.__droppedMap >= 1", timeout=30000)
    new_version = active_map(service)["version"]
    assert page.evaluate("() => document.body.dataset.mapVersion") == str(m["version"]), "the page missed it"
    # The socket drops and comes back (backoff 0.5 s).
    page.evaluate("() => { window.__dropMap = false; window.tableside.state.ws.close(); }")
    page.wait_for_function("v => document.body.dataset.mapVersion === String(v)", arg=new_version, timeout=30000)


def test_dragging_a_table_past_the_wall_keeps_the_view_and_the_table_under_the_cursor(page, service):
    # A tester dragged a table over the wall: the view zoomed out mid-drag and the table ran away
    # from the cursor (dropped at x -0.8 m, it landed at -1.5 m).
    m = active_map(service)
    x0, _, _, _ = wall_bounds(m)
    t = min(m["tables"], key=lambda x: x["x"])
    start_editing(page, service)
    scale = page.evaluate("() => window.tableside.mapView.view.scale")
    start = element_centre(page, f"#map .table[data-number='{t['number']}'] .table-top")
    end = world_to_client(page, x0 - 0.8, t["y"])
    page.mouse.move(*start)
    page.mouse.down()
    scales = []
    for k in range(1, 16):
        page.mouse.move(start[0] + (end[0] - start[0]) * k / 15, start[1] + (end[1] - start[1]) * k / 15)
        scales.append(page.evaluate("() => window.tableside.mapView.view.scale"))
    page.mouse.up()
    assert scales == [scale] * 15, "the view must not re-fit under the finger"
    dropped = page.evaluate(f"() => window.tableside.state.draft.table({t['number']})")
    assert dropped["x"] == pytest.approx(x0 - 0.8, abs=0.05)
    assert page.evaluate("() => window.tableside.mapView.view.scale") == scale, "nor after the drop"


def test_one_far_away_tag_does_not_shrink_the_restaurant(page, service):
    m = active_map(service)
    open_dashboard(page, service)
    bounds = page.evaluate("""async (m) => { const g = await import('/js/geometry.js');
        return g.mapBounds({...m, tags: [...m.tags, {uid: 'FF', x: 1000, y: -50}]}); }""", m)
    x0, y0, x1, y1 = wall_bounds(m)
    assert (bounds["minX"], bounds["minY"], bounds["maxX"], bounds["maxY"]) == pytest.approx((x0, y0, x1, y1))


def test_a_degraded_robot_says_its_wheels_are_silent_in_the_legends_colour(page, service):
    # A tester saw DEGRADED (README: the wheels are silent, the covariance grows) read "Working, but
    # a device has a problem" in the red the legend calls lost.
    open_dashboard(page, service)
    out = page.evaluate("""async () => { const w = await import('/js/words.js');
        const pose = (sx, mode) => ({x: 1, y: 2, yaw: 0, cov: [sx*sx, 0, 0, 0, sx*sx, 0, 0, 0, 0.01], mode});
        return { small: w.describeState(pose(0.1, 'DEGRADED')), big: w.describeState(pose(0.38, 'DEGRADED')),
                 wheels: w.describeState(pose(0.4, 'odometry')), colours: w.LEVEL_COLOURS }; }""")
    legend = dict(page.evaluate("""() => [...document.querySelectorAll('#legend span')].map(s =>
        [s.textContent.trim(), getComputedStyle(s.querySelector('i')).backgroundColor])"""))
    rgb = lambda h: f"rgb({int(h[1:3], 16)}, {int(h[3:5], 16)}, {int(h[5:7], 16)})"   # noqa: E731
    assert out["small"]["level"] == "warn" and rgb(out["colours"]["warn"]) == legend["unsure / wheels only"]
    assert out["small"]["headline"].startswith("No wheel readings: position uncertain and growing (±")
    assert "wheels stopped reporting" in out["small"]["detail"]
    assert "device has a problem" not in out["small"]["headline"]
    # Too uncertain: red, and the headline says lost too.
    for s in (out["big"], out["wheels"]):
        assert s["level"] == "lost" and rgb(out["colours"]["lost"]) == legend["lost"]
        assert s["headline"].startswith("Lost: "), s


def test_device_faults_from_the_stream_keep_one_line_per_device(page, service):
    # A tester's device list grew to ~70 red lines, one per stream event, over the 7 real ones.
    robots = service.get("/api/robots")
    rid = str((robots if isinstance(robots, list) else list(robots.values()))[0]["id"])
    open_dashboard(page, service)
    page.wait_for_selector(f".robot-card[data-robot='{rid}'] .devices li", timeout=30000)
    out = page.evaluate("""(rid) => {
        const ws = window.tableside.state.ws;
        for (let i = 0; i < 60; i++) ws.onmessage({ data: JSON.stringify({ type: 'device', robot: rid, device: 'rfid_middle',
            status: 'fault', message: 'no ACK for command 0x4A within 100 ms' }) });
        const card = document.querySelector(`.robot-card[data-robot='${rid}']`);
        const lis = [...card.querySelectorAll('.devices li')];
        return { total: lis.length, mine: lis.filter(li => li.dataset.device === 'rfid_middle').map(li => [li.textContent, li.className]),
                 names: lis.map(li => li.dataset.device) };
    }""", rid)
    assert len(out["mine"]) == 1, out
    text, cls = out["mine"][0]
    assert cls == "bad" and "no ACK" in text
    # Counted, not listed (the simulator's own faults of that reader may add to the 60).
    times = re.search(r"(\d+) times in the last", text)
    assert times and int(times.group(1)) >= 60, text
    assert out["total"] == len(set(out["names"])) <= 24, "one line per device"


def test_a_form_error_marks_its_field_and_goes_once_fixed(page, service):
    # A tester's '"x" is not a number' stayed up after a valid Apply, and the field was not marked.
    t = active_map(service)["tables"][6]
    start_editing(page, service)
    form = select_table(page, t["number"])
    form.locator("input[name=x]").fill("")
    form.locator("button[type=submit]").click()
    page.wait_for_function("() => /not a number/.test(document.querySelector('#banner-title').textContent)")
    x = page.locator(f"#selection-form form[data-table='{t['number']}'] input[name=x]")
    assert x.get_attribute("aria-invalid") == "true"
    assert page.locator(f"#selection-form form[data-table='{t['number']}'] input[name=y]").get_attribute("aria-invalid") is None
    assert x.evaluate("e => getComputedStyle(e).borderColor") == "rgb(196, 0, 26)"
    x.fill(str(round(t["x"] + 0.05, 2)))
    form.locator("button[type=submit]").click()
    page.wait_for_function(f"() => window.tableside.state.draft.table({t['number']}).x !== {t['x']}")
    assert page.is_hidden("#banner"), page.text_content("#banner")
    assert page.locator(f"#selection-form form[data-table='{t['number']}'] input[name=x]").get_attribute("aria-invalid") != "true"


def test_cannot_reach_goes_once_the_service_answers_again(page, service):
    t = active_map(service)["tables"][6]
    start_editing(page, service)
    page.route("**/api/map/validate", lambda route: route.abort())
    form = select_table(page, t["number"])
    form.locator("input[name=radius]").fill(str(round(t["radius"] + 0.01, 2)))
    form.locator("button[type=submit]").click()
    page.wait_for_function("() => /Cannot reach/.test(document.querySelector('#banner-title').textContent)", timeout=30000)
    page.unroute("**/api/map/validate")
    # The socket drops and comes back: the service is reachable again.
    page.evaluate("() => window.tableside.state.ws.close()")
    page.wait_for_function("() => document.querySelector('#banner').hidden", timeout=30000)


def test_a_refused_set_position_gives_advice_about_the_position(page, service):
    # A tester set a robot outside the walls: the refusal told him to "fix the problems listed,
    # then save again", the map editor's advice, with nothing listed and nothing to save.
    robots = service.get("/api/robots")
    rid = str((robots if isinstance(robots, list) else list(robots.values()))[0]["id"])
    open_dashboard(page, service)
    login(page, "ed", service.tokens["ed"])
    card = page.locator(f".robot-card[data-robot='{rid}']")
    card.locator(".set-pose summary").click()
    form = card.locator(".set-pose form")
    form.locator("input[name=x]").fill("50")
    form.locator("input[name=y]").fill("4")
    form.locator("input[name=yaw]").fill("0")
    form.locator("button.primary").click()
    page.wait_for_function("() => /Position not set/.test(document.querySelector('#banner-title').textContent)", timeout=30000)
    text = page.text_content("#banner-text")
    assert "save again" not in text and "problems listed" not in text
    assert "keeps the position it had" in text and "Set position" in text


def test_a_viewer_login_after_the_session_ended_keeps_the_draft_for_an_editor(page, service):
    # "Your changes are kept in this page. Log in again": a tester logged in as a viewer in that
    # dialog, and the draft was thrown away without a word.
    t = active_map(service)["tables"][7]
    new_r = round(t["radius"] + 0.03, 2)
    start_editing(page, service)
    form = select_table(page, t["number"])
    form.locator("input[name=radius]").fill(str(new_r))
    form.locator("button[type=submit]").click()
    page.wait_for_selector("#draft-status:has-text('Unsaved')")
    page.evaluate("() => fetch('/api/auth/logout', { method: 'POST' })")       # another tab
    page.click("#save")
    page.wait_for_selector("#login-dialog[open]", timeout=30000)
    answer_login_dialog(page, "vera", service.tokens["vera"])
    page.wait_for_function("() => /cannot save map changes/.test(document.querySelector('#banner-title').textContent)")
    assert "kept in this page" in page.text_content("#banner-text")
    assert page.evaluate("() => window.tableside.hasUnsavedDraft()") is True
    # The viewer logs out (nothing to confirm: the draft stays) and an editor logs in: it is back.
    dialogs = []
    page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
    page.click("#logout-button")
    page.wait_for_selector("#login-button:not([hidden])")
    login(page, "ed", service.tokens["ed"])
    page.wait_for_selector("#draft-status:has-text('Unsaved')")
    assert dialogs == []
    assert save_and_wait(page).startswith("Saved"), page.text_content("#banner")
    saved = next(x for x in active_map(service)["tables"] if x["number"] == t["number"])
    assert saved["radius"] == pytest.approx(new_r)


def test_a_decimal_comma_and_a_negative_radius_are_refused_in_words(page, service):
    # A tester typed "5,2" for x and got 52 (Chromium's number input reads a thousands separator),
    # and a negative radius went to the map, where the SVG logged errors.
    t = active_map(service)["tables"][8]
    console = []
    page.on("console", lambda msg: console.append(msg.text) if msg.type == "error" else None)
    start_editing(page, service)
    form = select_table(page, t["number"])
    x = form.locator("input[name=x]")
    x.fill("")
    x.press_sequentially("5,2")
    form.locator("button[type=submit]").click()
    page.wait_for_function("() => /is not a number/.test(document.querySelector('#banner-title').textContent)")
    assert "Use a point for decimals: 5.2, not 5,2." in page.text_content("#banner-text")
    assert x.get_attribute("aria-invalid") == "true"
    assert page.evaluate(f"() => window.tableside.state.draft.table({t['number']}).x") == t["x"]
    x.fill(str(t["x"]))
    form.locator("input[name=radius]").fill("-0.3")
    form.locator("button[type=submit]").click()
    page.wait_for_function("() => /radius is more than 0/.test(document.querySelector('#banner-title').textContent)")
    assert page.evaluate(f"() => window.tableside.state.draft.table({t['number']}).radius") == t["radius"]
    assert form.locator("input[name=radius]").get_attribute("aria-invalid") == "true"
    assert not [c for c in console if "negative" in c], console


def test_the_grid_preview_refuses_a_blank_corner(page, service):
    # A tester's Preview took a blank corner as x = 0 and showed 1540 tags.
    start_editing(page, service)
    page.click("#pantry-details summary")
    gf = page.locator("#grid-form")
    gf.locator("input[name=x0]").fill("")
    page.click("#grid-preview")
    page.wait_for_function("() => /needs its four corners/.test(document.querySelector('#banner-title').textContent)")
    assert gf.locator("input[name=x0]").get_attribute("aria-invalid") == "true"
    assert page.locator("#map .layer-preview *").count() == 0


def test_history_diff_lines_have_units(page, service):
    # A tester read "x 6.45 → 6.75", "radius 0.500 → 0.400": no units, three decimals here, two elsewhere.
    open_dashboard(page, service)
    lines = page.evaluate("""async () => { const a = await import('/js/app.js');
        return a.diffLines({tables: {added: [], removed: [], changed: [{number: 7, fields: {
            x: {from: 6.45, to: 6.75}, radius: {from: 0.5, to: 0.4}, sign_height: {from: 1.3, to: 1.25}, sign_yaw: {from: 0, to: Math.PI}}}]},
          tags: {added: [], removed: [], changed: [{uid: '04AB', fields: {y: {from: 2, to: 2.5}}}]}, pantry: null, walls: null}); }""")
    assert lines == ["change table 7 (x 6.45 m → 6.75 m, radius 0.50 m → 0.40 m, sign height 1.30 m → 1.25 m, sign direction 0° → 180°)",
                     "change tag 04AB (y 2.00 m → 2.50 m)"]


def test_keyboard_focus_shows_a_clear_ring(page, service):
    # A tester tabbed to "Fit": only 68 pixels changed (a 1 px ring on the button's 2 px border).
    open_dashboard(page, service)
    page.focus("#fit")
    page.keyboard.press("Shift+Tab")
    page.keyboard.press("Tab")   # keyboard focus: :focus-visible applies
    ring = page.evaluate("""() => { const e = document.activeElement, c = getComputedStyle(e);
        return { id: e.id, style: c.outlineStyle, width: parseFloat(c.outlineWidth), offset: parseFloat(c.outlineOffset) }; }""")
    assert ring["id"] == "fit"
    assert ring["style"] == "solid" and ring["width"] >= 3 and ring["offset"] >= 1, ring


def test_on_a_phone_the_editor_leaves_a_usable_map(browser, service):
    # A tester edited on a 390 px phone: the tools took three rows, the legend two, and the
    # restaurant was drawn about 145 px wide with table numbers running together.
    m = active_map(service)
    x0, _, x1, _ = wall_bounds(m)
    ctx = browser.new_context(viewport={"width": 390, "height": 844}, has_touch=True, is_mobile=True)
    page = ctx.new_page()
    try:
        start_editing(page, service)
        drawn = page.evaluate("() => window.tableside.mapView.view.scale") * (x1 - x0)
        assert drawn >= 0.75 * 390, f"the restaurant is drawn {drawn:.0f} px wide"
        assert page.evaluate("() => document.documentElement.scrollWidth") <= 390, "no sideways page scroll"
        # Every tool is still reachable (the row scrolls sideways) and works.
        page.locator("#check").scroll_into_view_if_needed()
        box = page.locator("#check").bounding_box()
        assert box and box["x"] >= 0 and box["x"] + box["width"] <= 390
        page.click("#check")
        page.wait_for_function("() => /map is fine|problem/.test(document.querySelector('#banner-title').textContent)", timeout=30000)
    finally:
        ctx.close()


def test_the_login_rate_limit_says_one_waiting_time(page, service):
    # "wait 4 s and try again ... Too many attempts. Wait a minute and try again."
    open_dashboard(page, service)
    page.route("**/api/auth/login", lambda route: route.fulfill(
        status=429, content_type="application/json", body='{"detail": "too many failed logins for ed; wait 4 s and try again"}'))
    page.click("#login-button")
    page.fill("#login-dialog input[name=name]", "ed")
    page.fill("#login-dialog input[name=token]", "wrong")
    page.click("#login-dialog button[value=login]")
    page.wait_for_function("() => document.querySelector('#login-error').textContent !== ''")
    text = page.text_content("#login-error")
    assert "wait 4 s" in text and "minute" not in text, text
    page.fill("#login-dialog input[name=token]", "")
    assert page.text_content("#login-error") == "", "the old answer goes once the person types"


def test_a_degraded_service_without_a_stated_problem_names_the_device(page, service):
    # The badge said "Live · degraded" with an empty tooltip and the attention box stayed hidden:
    # /api/health said degraded with problems [], the cause (a gyro not connected) was in a card.
    robots = service.get("/api/robots")
    name = str((robots if isinstance(robots, list) else list(robots.values()))[0].get("name")
               or (robots if isinstance(robots, list) else list(robots.values()))[0]["id"])
    page.route("**/api/health", lambda route: route.fulfill(
        status=200, content_type="application/json", body='{"status": "degraded", "problems": []}'))
    page.route("**/api/robots/*/devices", lambda route: route.fulfill(
        status=200, content_type="application/json",
        body='{"devices": {"gyro": {"connected": false}, "wheels": {"connected": true, "last_seen": null}}, "running": true}'))
    open_dashboard(page, service)
    page.wait_for_selector("#health-problems:not([hidden]) li", timeout=30000)
    page.wait_for_function("() => /gyro not connected/.test(document.querySelector('#health-problems').textContent)", timeout=30000)
    assert f"{name}: gyro not connected" in page.text_content("#health-problems")
    assert "wheels" not in page.text_content("#health-problems")
    assert "gyro not connected" in page.get_attribute("#connection", "title")


def test_a_tag_grid_over_existing_tags_is_shown_and_refused(page, service):
    # The default grid corners lay over the seeded pantry grid: Generate stacked 266 tags on the
    # 105 there, 49 spots holding two tags; the preview showed nothing of it.
    m = active_map(service)
    tag = m["tags"][len(m["tags"]) // 2]
    start_editing(page, service)
    page.click("#pantry-details summary")
    gf = page.locator("#grid-form")
    for name, value in (("x0", tag["x"] - 0.05), ("y0", tag["y"] - 0.05), ("x1", tag["x"] + 0.05), ("y1", tag["y"] + 0.05)):
        gf.locator(f"input[name={name}]").fill(f"{value:.3f}")
    gf.locator("input[name=spacing]").fill("5")
    page.click("#grid-preview")
    page.wait_for_function("() => /would land on tags already on the map/.test(document.querySelector('#banner-title').textContent)")
    assert page.locator("#map .layer-preview .preview-tag.clash").count() >= 1
    gf.locator("button.primary").click()
    page.wait_for_function("() => /^Not added/.test(document.querySelector('#banner-title').textContent)")
    assert active_map(service)["version"] == m["version"]
    assert len(active_map(service)["tags"]) == len(m["tags"])


def test_tables_can_be_selected_moved_and_deleted_from_the_keyboard(page, service):
    # A tester found no map item reachable with Tab: with the keyboard one could not select, move
    # or delete a table.
    t = active_map(service)["tables"][9]
    start_editing(page, service)
    sel = f"#map .table[data-number='{t['number']}']"
    assert page.get_attribute(sel, "tabindex") == "0"
    page.focus(sel)
    page.keyboard.press("Enter")
    page.locator(f"#selection-form form[data-table='{t['number']}']").wait_for()
    page.keyboard.press("ArrowRight")
    page.keyboard.press("ArrowRight")
    page.keyboard.press("Shift+ArrowUp")
    moved = page.evaluate(f"() => window.tableside.state.draft.table({t['number']})")
    assert moved["x"] == pytest.approx(t["x"] + 0.10) and moved["y"] == pytest.approx(t["y"] + 0.01)
    assert page.evaluate("() => document.activeElement.dataset.number") == str(t["number"]), "focus stays on the table"
    page.keyboard.press("Delete")
    assert page.evaluate(f"() => window.tableside.state.draft.table({t['number']})") is None
    page.keyboard.press("Control+z")
    assert page.evaluate(f"() => window.tableside.state.draft.table({t['number']}).x") == pytest.approx(t["x"] + 0.10)


def test_carrying_changes_over_names_a_tag_both_placed_once(page, service):
    open_dashboard(page, service)
    base = {"version": 1, "tables": [], "tags": [], "pantry": None}
    theirs = {**base, "version": 2, "tags": [{"uid": "04AB", "x": 1.0, "y": 1.0}]}
    out = page.evaluate(REBASE_JS, [base, [["addTag", 2.0, 2.0, "04AB"]], theirs])
    assert out["map"]["tags"] == [{"uid": "04AB", "x": 2.0, "y": 2.0}]
    assert out["conflicts"] == ["tag 04AB: you both added it, at different places (yours is kept; theirs was at (1, 1) m)"]
