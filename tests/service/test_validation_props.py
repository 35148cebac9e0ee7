"""Properties of map validation: any JSON gets an answer (never an exception), and the overlap and
outside-the-walls verdicts agree with the geometry they claim."""
from __future__ import annotations

import math

from hypothesis import assume, given, settings
from hypothesis import strategies as st

from backend.store.validation import validate_map

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=8)
map_like = st.fixed_dictionaries({}, optional={
    "tables": st.lists(st.dictionaries(st.sampled_from(["number", "x", "y", "radius", "sign_height", "sign_yaw"]),
                                       json_values, max_size=6) | json_values, max_size=4) | json_values,
    "tags": st.lists(st.dictionaries(st.sampled_from(["uid", "x", "y"]), json_values) | json_values, max_size=4),
    "pantry": json_values, "walls": json_values, "sign_diameter": json_values})


@settings(max_examples=100)
@given(st.one_of(json_values, map_like))
def test_any_json_gets_problems_not_an_exception(doc):
    problems = validate_map(doc)
    assert isinstance(problems, list)
    assert all(isinstance(p["message"], str) and p["message"] and p["kind"] for p in problems)


coord = st.floats(min_value=1.0, max_value=9.0)
radius = st.floats(min_value=0.2, max_value=0.8)


@settings(max_examples=300)
@given(coord, coord, radius, coord, coord, radius)
def test_overlap_verdict_matches_the_distance(x1, y1, r1, x2, y2, r2):
    gap = math.hypot(x1 - x2, y1 - y2) - r1 - r2
    m = {"tables": [{"number": 1, "x": x1, "y": y1, "radius": r1, "sign_height": 1.3, "sign_yaw": 0.0},
                    {"number": 2, "x": x2, "y": y2, "radius": r2, "sign_height": 1.3, "sign_yaw": 0.0}],
         "walls": [[0, 0, 10, 0], [10, 0, 10, 10], [10, 10, 0, 10], [0, 10, 0, 0]]}
    overlap = any(p["kind"] == "table_overlap" for p in validate_map(m))
    if abs(gap) > 1e-9:
        assert overlap == (gap < 0)


@settings(max_examples=300)
@given(st.floats(min_value=-3, max_value=13), st.floats(min_value=-3, max_value=13))
def test_tag_outside_verdict_matches_the_walls(x, y):
    # Within a nanometre of the outline the verdict is the validator's tolerance, not geometry.
    assume(not any(0 < abs(v - edge) <= 1e-6 for v in (x, y) for edge in (0, 10)))
    m = {"tables": [], "tags": [{"uid": "ab", "x": x, "y": y}],
         "walls": [[0, 0, 10, 0], [10, 0, 10, 10], [10, 10, 0, 10], [0, 10, 0, 0]]}
    outside = [p for p in validate_map(m) if p["kind"] == "tag_outside"]
    assert bool(outside) == (not (0 <= x <= 10 and 0 <= y <= 10))
    if outside:
        assert outside[0]["tag"] == "ab"


def test_random_table_writes_never_500_and_refusals_store_nothing(service_factory):
    """Arbitrary JSON bodies at the table routes: every answer is 2xx or a 4xx with a message, and a
    refused write leaves the database exactly as it was."""
    from hypothesis import HealthCheck

    svc = service_factory()
    field_values = st.one_of(st.none(), st.booleans(), st.integers(-2000, 2000), st.text(max_size=4),
                             st.floats(allow_nan=False, allow_infinity=False, width=32), st.lists(st.integers(), max_size=2))
    bodies = st.dictionaries(st.sampled_from(["number", "x", "y", "radius", "sign_height", "sign_yaw",
                                              "sign_diameter", "sign_colour", "extra"]), field_values, max_size=7)

    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.sampled_from(["post", "patch"]), st.integers(0, 14), bodies)
    def run(method, number, body):
        before = svc.snapshot()
        path = "/api/tables" if method == "post" else f"/api/tables/{number}"
        r = getattr(svc.client, method)(path, json=body, headers=svc.auth("editor"))
        assert r.status_code < 500, r.text
        if r.status_code >= 400:
            assert isinstance(r.json()["detail"], str) and r.json()["detail"]
            assert svc.snapshot() == before
        else:
            assert svc.client.post("/api/map/validate", json=svc.client.get("/api/map").json()).json()["ok"]

    run()


def test_an_l_shaped_room_keeps_its_notch_outside():
    # 10 × 8 m with the north-east 4 × 3 m corner cut away, given as a closed outline
    outline = [[0, 0], [10, 0], [10, 5], [6, 5], [6, 8], [0, 8]]
    def check(tags=(), tables=()):
        return {p["kind"] for p in validate_map({"walls": outline, "tags": list(tags), "tables": list(tables)})}
    assert check(tags=[{"uid": "a1", "x": 8.0, "y": 6.5}]) == {"tag_outside"}          # in the notch
    assert check(tags=[{"uid": "a1", "x": 8.0, "y": 4.5}, {"uid": "a2", "x": 3.0, "y": 7.5}]) == set()
    table = {"number": 1, "radius": 0.4, "sign_height": 1.3, "sign_yaw": 0.0}
    assert "table_outside" in check(tables=[{**table, "x": 8.0, "y": 6.5}])
    assert "table_outside" in check(tables=[{**table, "x": 6.2, "y": 4.8}])            # pokes through the corner
    assert check(tables=[{**table, "x": 5.0, "y": 3.0}]) == set()


def test_absurdly_large_maps_are_refused_before_the_quadratic_checks():
    problems = validate_map({"tables": [{"number": i, "x": 0, "y": 0, "radius": 1, "sign_height": 1, "sign_yaw": 0}
                                        for i in range(1, 5001)]})
    assert len(problems) == 1 and problems[0]["kind"] == "invalid" and "at most 999" in problems[0]["message"]


# -- sign visibility: the vectorised check against the per-point loop it replaced ------------------
def _visible_by_the_loop(t, room, walls, tables, pantry) -> bool:
    """The loop validate_map ran until 2026-12-15 (52 s on 999 packed tables), kept as the reference."""
    from backend.store.validation import (ROBOT_RADIUS, VIEW_ANGLES, VIEW_DISTANCES, _in_pantry,
                                          _segments_cross, _wall_distance)

    def free(pt) -> bool:
        if room.bounds:
            if not room.contains(pt, margin=ROBOT_RADIUS):
                return False
            if any(_wall_distance(pt, w) < ROBOT_RADIUS for w in walls):
                return False
        if any(math.hypot(pt[0] - o["x"], pt[1] - o["y"]) < o["radius"] + ROBOT_RADIUS for o in tables):
            return False
        return not _in_pantry(pt, pantry, margin=ROBOT_RADIUS)

    sign = (t["x"], t["y"])
    for face in (0.0, math.pi):
        for a in VIEW_ANGLES:
            direction = t["sign_yaw"] + face + a
            for d in VIEW_DISTANCES:
                pt = (sign[0] + d * math.cos(direction), sign[1] + d * math.sin(direction))
                if free(pt) and not any(_segments_cross(pt, sign, w[:2], w[2:]) for w in walls):
                    return True
    return False


ROOMS = [
    [],                                                                     # no walls
    [[0, 0, 10, 0], [10, 0, 10, 8], [10, 8, 0, 8], [0, 8, 0, 0]],           # a closed box
    [[0, 0, 10, 0], [10, 0, 10, 4], [10, 4, 5, 4], [5, 4, 5, 8], [5, 8, 0, 8], [0, 8, 0, 0]],  # an L
    [[0, 0, 10, 0], [0, 8, 10, 8], [4, 2, 4, 6], [6, 1, 8, 3]],             # open walls and partitions
]


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(range(len(ROOMS))),
       st.lists(st.tuples(st.floats(-1, 11), st.floats(-1, 9), st.floats(0.2, 1.2), st.floats(-4, 4)),
                min_size=1, max_size=12),
       st.booleans())
def test_sign_visibility_is_the_per_point_loops_verdict(room_i, raw_tables, with_pantry):
    from backend.store.validation import _Room, _SignViews
    walls = [list(map(float, w)) for w in ROOMS[room_i]]
    tables = [{"number": i + 1, "x": x, "y": y, "radius": r, "sign_yaw": yaw} for i, (x, y, r, yaw) in enumerate(raw_tables)]
    pantry = {"x": 5.0, "y": 7.2, "yaw": -math.pi / 2, "width": 0.9, "depth": 0.9} if with_pantry else None
    room = _Room(walls)
    views = _SignViews(room, walls, tables, pantry)
    for t in tables:
        assert views.from_some_aisle(t) == _visible_by_the_loop(t, room, walls, tables, pantry), t


def test_a_map_of_999_packed_tables_gets_the_loops_verdicts():
    # A tester's map (unauthenticated POST /api/map/validate) took 52 s of CPU in the loop: 999
    # tables at 0.5 m spacing in a walled room. Speed is bench/'s business; this checks the verdicts.
    from backend.store.validation import _Room, _SignViews
    tables = [{"number": i + 1, "x": 1 + (i % 37) * 0.5, "y": 1 + (i // 37) * 0.5, "radius": 0.2,
               "sign_height": 1.3, "sign_yaw": 0.0} for i in range(999)]
    walls = [[0.0, 0.0, 20.0, 0.0], [20.0, 0.0, 20.0, 15.0], [20.0, 15.0, 0.0, 15.0], [0.0, 15.0, 0.0, 0.0]]
    problems = validate_map({"tables": tables, "walls": walls})
    hidden = {p["table"] for p in problems if p["kind"] == "sign_hidden"}
    room, views = _Room(walls), _SignViews(_Room(walls), walls, tables, None)
    for t in tables[::25] + tables[37 * 13:37 * 13 + 37:6]:      # the edges and the packed middle
        assert (t["number"] not in hidden) == _visible_by_the_loop(t, room, walls, tables, None)
    assert 0 < len(hidden) < len(tables)


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(range(len(ROOMS))),
       st.lists(st.tuples(st.floats(-2, 12), st.floats(-2, 10), st.sampled_from([0.0, 0.0, 0.3, 1.0])), max_size=40),
       st.lists(st.sampled_from([(0.0, 3.0), (10.0, 2.0), (5.0, 6.0), (5.0, 4.0), (2.5, 0.0)]), max_size=5))
def test_contains_all_is_contains_point_by_point(room_i, pts, on_walls):
    from backend.store.validation import _Room
    room = _Room([list(map(float, w)) for w in ROOMS[room_i]])
    points = [(x, y) for x, y, _ in pts] + list(on_walls)        # points exactly on a wall too
    margins = [m for _, _, m in pts] + [0.0] * len(on_walls)
    assert room.contains_all(points, margins) == [room.contains(p, margin=m) for p, m in zip(points, margins)]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.3), st.floats(0.0, 0.3)), max_size=40),
       st.sampled_from([0.0, 0.0275, 0.028, 0.0285]))
def test_stacked_tags_are_exactly_the_pairs_closer_than_a_tag(points, snap):
    # The vectorised cell search against every pair, on clusters dense enough to have many.
    import math

    from backend.store.validation import MIN_TAG_SPACING, _stacked_tags
    if snap:
        points = [(round(x / snap) * snap, round(y / snap) * snap) for x, y in points]
    tags = [(f"{i:04x}", x, y) for i, (x, y) in enumerate(points)]
    want = {tuple(sorted((a[0], b[0]))) for k, a in enumerate(tags) for b in tags[k + 1:]
            if math.hypot(a[1] - b[1], a[2] - b[2]) < MIN_TAG_SPACING}
    got = [(p["other"], p["tag"]) for p in _stacked_tags(tags)]
    assert len(got) == len(set(got)) and set(got) == want
