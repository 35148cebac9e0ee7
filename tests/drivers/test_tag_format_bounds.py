"""map_bounds must accept every wall form the store and the simulator use."""
from drivers.sim.demo import demo_map
from drivers.tag_format import map_bounds


def test_bounds_of_the_demo_map_with_segment_walls_cover_its_walls():
    m = demo_map()
    x0, y0, x1, y1 = map_bounds(m, margin=0.0)
    for w in m["walls"]:
        assert x0 <= min(w[0], w[2]) and max(w[0], w[2]) <= x1
        assert y0 <= min(w[1], w[3]) and max(w[1], w[3]) <= y1


def test_point_list_walls_are_still_read():
    m = {"walls": [[[0, 0], [4, 0], [4, 3]]]}
    assert map_bounds(m, margin=0.5) == (-0.5, -0.5, 4.5, 3.5)
