"""A sign's ring touching things of its own colour (backend.vision.detect.mended_candidate).

Violet clutter behind a sign — a wall panel, a napkin, the ring of a sign further away — joins the
ring's blob in the colour mask, and the blob's outer contour then follows the clutter. The outer
ellipse fitted to it was too large and off-centre: the sign's centre (and so its position) moved
by several pixels, part of the ring counted as hidden, and the sign went unread. The white disk's
boundary is untouched by what lies outside the ring; the detector mends the outer edge from it.

Scenes here: a sign 0.6–2.5 m away, turned up to 50°, with a ring-coloured panel 5–40 cm behind
it overlapping one side of its outline; a sign in front of a violet wall (no outer edge at all);
and a grey bar in front of a ring and the white disk's edge (a real occluder, which must still
count as one).
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from backend.vision.calibration import StereoCalibration
from backend.vision.detect import detect
from backend.vision.locate import locate
from backend.vision.ocr import READ_MAX_OCCLUDED, wholly_visible
from backend.vision.signs import RING_HUE_OPENCV
from backend.vision.synth import Conditions, Patch, facing_camera, project_point, random_sign_in_view, render_stereo_pair

CALIB = StereoCalibration.ideal()
FX = CALIB.fx


def _ring_coloured_panel(rng, shape=(64, 64)) -> np.ndarray:
    """A BGR panel in the ring's hue band (a slightly different violet, a little texture)."""
    h = int(np.clip(RING_HUE_OPENCV + rng.normal(0, 4), RING_HUE_OPENCV - 8, RING_HUE_OPENCV + 8))
    hsv = np.zeros(shape + (3,), np.uint8)
    hsv[..., 0] = h
    hsv[..., 1] = int(rng.uniform(170, 255))
    hsv[..., 2] = np.clip(rng.uniform(150, 250) + rng.normal(0, 6, shape), 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def _conditions(rng) -> Conditions:
    return Conditions(gain=rng.uniform(0.8, 1.2), gamma=rng.uniform(0.9, 1.1), blur_sigma=rng.uniform(0.0, 0.6),
                      noise_sigma=rng.uniform(0.5, 2.5), jpeg_quality=int(rng.integers(80, 95)))


def _sign_pose(rng, z_range=(0.6, 2.5)):
    z = rng.uniform(*z_range)
    r = 0.15 * FX / z
    u = rng.uniform(r * 1.5 + 4, 511 - r * 1.5 - 4 - 0.12 * FX / z)
    v = rng.uniform(r * 1.4 + 4, 383 - r * 1.4 - 4)
    p = np.array([(u - CALIB.cx) * z / FX, (v - CALIB.cy) * z / FX, z])
    turn, phi = rng.uniform(0.0, math.radians(50)), rng.uniform(0, 2 * math.pi)
    T = facing_camera(p, yaw=turn * math.cos(phi), pitch=turn * math.sin(phi), roll=rng.uniform(-0.1, 0.1), aim=True)
    return p, T, r


def _panel_behind(rng, p, r_px):
    """A violet panel 5–40 cm behind the sign, overlapping one side of its outline."""
    back = rng.uniform(0.05, 0.4)
    q = p * (p[2] + back) / p[2]                    # on the sign's line of sight, further away
    ang = rng.uniform(0, 2 * math.pi)
    size = rng.uniform(0.15, 0.35) * q[2] / p[2]    # 15-35 cm at the sign's distance
    shift = (0.15 + 0.5 * size * rng.uniform(0.3, 0.9)) * q[2] / p[2]
    q = q + shift * np.array([math.cos(ang), math.sin(ang), 0.0])
    return Patch(_ring_coloured_panel(rng), facing_camera(q, aim=True), size, size * rng.uniform(0.6, 1.6))


def _nearest(dets, uv):
    return min(dets, key=lambda d: math.hypot(d.center_px[0] - uv[0], d.center_px[1] - uv[1]), default=None)


def _panel_scenes(seed, count):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        n = int(rng.integers(1, 1000))
        p, T, r = _sign_pose(rng)
        sign = (n, T, 0.30)
        left, right = render_stereo_pair(CALIB, [sign], rng=rng, conditions=_conditions(rng),
                                         extra_patches=[_panel_behind(rng, p, r)])
        yield n, p, r, left, right


def test_a_ring_touching_a_violet_panel_keeps_its_centre_and_is_read():
    """The panel joins the ring's blob in most scenes; the sign is still found where it is (the
    perspective centre within about a pixel), wholly visible, read, and located."""
    read = errs = 0
    worst = []
    scenes = list(_panel_scenes(77100, 24))
    for n, p, r, left, right in scenes:
        uv = project_point(CALIB, p)
        det = _nearest(detect(left), uv)
        assert det is not None, f"sign {n} at {p[2]:.2f} m not found"
        err = math.hypot(det.center_px[0] - uv[0], det.center_px[1] - uv[1])
        worst.append(err / max(1.0, 0.02 * r))
        assert det.occluded <= READ_MAX_OCCLUDED, (n, p[2], det.occluded)
        assert wholly_visible(det), (n, p[2], det)
        obs = locate(left, right, CALIB)
        o = min(obs, key=lambda o: math.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1]))
        assert o.number in (None, n), f"misread {n} as {o.number}"
        read += o.number == n
        if o.position is not None:
            errs += np.linalg.norm(o.position - p) > 0.02 * p[2]
    assert max(worst) <= 1.5, sorted(worst)[-5:]
    assert read >= len(scenes) - 1, f"{read} of {len(scenes)} read"
    assert errs == 0


def test_the_panel_really_joins_the_ring_in_the_mask():
    """The scenes above are the hard case: in most of them the ring and the panel are one blob."""
    from backend.vision.detect import ring_mask
    joined = 0
    scenes = list(_panel_scenes(77100, 24))
    for n, p, r, left, _right in scenes:
        mask = ring_mask(cv2.cvtColor(left, cv2.COLOR_BGR2HSV))
        uv = project_point(CALIB, p)
        count, labels = cv2.connectedComponents(mask)
        # the ring's label: the mask at a point on the ring (0.88 of the radius, left/right/up/down)
        ring_labels = {int(labels[int(round(uv[1] + dy * 0.88 * r)), int(round(uv[0] + dx * 0.88 * r))])
                       for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
                       if 0 <= uv[1] + dy * 0.88 * r < mask.shape[0] and 0 <= uv[0] + dx * 0.88 * r < mask.shape[1]}
        ring_labels.discard(0)
        area = max((np.count_nonzero(labels == k) for k in ring_labels), default=0)
        joined += area > 1.3 * math.pi * r * r * (1 - 0.76 ** 2)   # the blob is much more than a ring
    assert joined >= len(scenes) // 2


def test_a_sign_on_a_violet_wall_is_found_from_its_white_disk():
    """No outer edge at all: the ring lies on a wall of its own colour. The sign is found from its
    white disk and read; the mending must not fit an outer edge to the few contour points there are."""
    rng = np.random.default_rng(77200)
    found = read = 0
    for _ in range(8):
        n, p = random_sign_in_view(rng, (0.8, 2.0), (0.2, 0.15))
        z = p[2]
        T = facing_camera(p, yaw=rng.uniform(-0.3, 0.3), aim=True)
        wall = Patch(_ring_coloured_panel(rng, (32, 32)), facing_camera([0, 0, z + 0.5]), 4.0 * (z + 0.5), 3.0 * (z + 0.5))
        left, right = render_stereo_pair(CALIB, [(n, T, 0.30)], rng=rng, conditions=_conditions(rng), extra_patches=[wall])
        uv = project_point(CALIB, p)
        det = _nearest(detect(left), uv)
        if det is not None and math.hypot(det.center_px[0] - uv[0], det.center_px[1] - uv[1]) <= 2.0:
            found += 1
        obs = locate(left, right, CALIB)
        assert all(o.number in (None, n) for o in obs)
        read += any(o.number == n for o in obs)
    assert found == 8
    assert read >= 7


def test_a_grey_bar_over_the_ring_and_the_disk_edge_is_never_read_through():
    """The mending must not make a hidden part of a sign look whole: a bar 10 cm in front of the
    sign over 0.6-1.1 of its radius (the ring and the white disk's edge, where a digit's end may
    be) leaves the sign not wholly visible, and it is not read."""
    rng = np.random.default_rng(77300)
    for _ in range(6):
        n = int(rng.integers(100, 1000))
        z = rng.uniform(0.8, 1.6)
        p = np.array([rng.uniform(-0.1, 0.1) * z, rng.uniform(-0.1, 0.1) * z, z])
        T = facing_camera(p, yaw=rng.uniform(-0.2, 0.2), aim=True)
        grey = np.full((8, 8, 3), int(rng.uniform(60, 200)), np.uint8)
        side = rng.choice([-1.0, 1.0])
        bar = Patch(grey, facing_camera((p + np.array([side * 0.1275, 0.0, 0.0])) * (z - 0.1) / z, aim=True),
                    0.075 * (z - 0.1) / z, 0.5)
        left, right = render_stereo_pair(CALIB, [(n, T, 0.30)], rng=rng, conditions=_conditions(rng), extra_patches=[bar])
        det = _nearest(detect(left), project_point(CALIB, p))
        assert det is None or not wholly_visible(det), (n, det.occluded, det.edge_coverage)
        assert all(o.number is None for o in locate(left, right, CALIB))
