"""Detection, reading and stereo location on rendered scenes with known truth (issue 3 targets).

Seeds here are not the ones λ/μ and λ_d/μ_d were calibrated on (1234–1235, 4321–4322, see
backend.vision.ocr), nor the development seeds (8001–8003).
"""
from __future__ import annotations

import numpy as np
import pytest

from backend.vision.calibration import StereoCalibration
from backend.vision.detect import detect as detect_rings
from backend.vision.locate import detect, locate
from backend.vision.synth import Conditions, Patch, facing_camera, project_point, render_stereo_pair

CALIB = StereoCalibration.ideal()
RNG_NUMBERS = np.random.default_rng(20261214)
# The map's candidate numbers (a restaurant's tables); one-digit variants outside it are still
# checked as rivals, so a read is only accepted if no similar number fits better.
NUMBERS = sorted(set(int(n) for n in RNG_NUMBERS.integers(1, 1000, size=150)))


def _textured_background(rng, h=384, w=512):
    """Wood-, skin- and red-cloth-like clutter: the colours a restaurant is full of."""
    small = np.zeros((h // 16, w // 16, 3), np.float32)
    hues = rng.choice([10, 20, 170, 5, 60, 100], size=small.shape[:2])
    import cv2
    hsv = np.stack([hues, rng.uniform(40, 220, small.shape[:2]), rng.uniform(40, 230, small.shape[:2])], -1)
    bgr = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR).astype(np.float32)
    bg = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_NEAREST)
    bg += rng.normal(0, 8, bg.shape).astype(np.float32)
    return np.clip(bg, 0, 255).astype(np.uint8)


def _scene(rng, z_range, n_signs, hard=False):
    signs, truth = [], []
    tries = 0
    while len(signs) < n_signs and tries < 50:
        tries += 1
        Z = rng.uniform(*z_range)
        u, v = rng.uniform(70, 442), rng.uniform(70, 314)
        p = np.array([(u - 255.5) * Z / 420, (v - 191.5) * Z / 420, Z])
        r_px = 0.15 * 420 / Z
        if u - r_px < 2 or u + r_px > 509 or v - r_px < 2 or v + r_px > 381:
            continue  # keep the whole sign in view
        uv = project_point(CALIB, p)
        if any(np.hypot(*(uv - project_point(CALIB, q))) < 0.15 * 420 / Z + 0.15 * 420 / q[2] + 4 for q, _ in truth):
            continue  # no overlapping signs
        yaw = rng.uniform(-1.05, 1.05) + (np.pi if rng.random() < 0.3 else 0.0)  # 30 % seen from behind
        n = int(rng.choice(NUMBERS))
        signs.append((n, facing_camera(p, yaw=yaw, roll=rng.uniform(-0.06, 0.06), aim=True), 0.30))
        truth.append((p, n))
    if hard:
        cond = Conditions(gain=rng.uniform(0.5, 1.5), gamma=rng.uniform(0.6, 1.6),
                          white_balance=tuple(rng.uniform(0.8, 1.2, 3)), gradient=rng.uniform(0, 0.4),
                          blur_sigma=rng.uniform(0.5, 1.5), noise_sigma=rng.uniform(2, 6),
                          jpeg_quality=int(rng.integers(50, 80)), right_gain=rng.uniform(0.9, 1.1))
    else:
        cond = Conditions(gain=rng.uniform(0.6, 1.4), gamma=rng.uniform(0.8, 1.25),
                          white_balance=tuple(rng.uniform(0.9, 1.1, 3)), blur_sigma=rng.uniform(0.0, 0.7),
                          noise_sigma=rng.uniform(0, 3), jpeg_quality=int(rng.integers(75, 95)))
    bg = _textured_background(rng) if rng.random() < 0.5 else None
    left, right = render_stereo_pair(CALIB, signs, background=bg, rng=rng, conditions=cond)
    return left, right, truth


def _match(obs, truth):
    """Pair each true sign with the observation whose centre is nearest its projection."""
    out = []
    for p, n in truth:
        uv = project_point(CALIB, p)
        best = min(obs, key=lambda o: np.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1]), default=None)
        if best is not None and np.hypot(best.center_px[0] - uv[0], best.center_px[1] - uv[1]) < 0.3 * 63 / p[2] + 3:
            out.append((p, n, best))
        else:
            out.append((p, n, None))
    return out


def _run_scenes(seed, ranges):
    rng = np.random.default_rng(seed)
    rows = []  # (Z, true number, read number or -1 (missed), 3D error or nan)
    for z_range, count in ranges:
        for _ in range(count):
            left, right, truth = _scene(rng, z_range, int(rng.integers(1, 4)))
            obs = locate(left, right, CALIB, numbers=NUMBERS)
            for p, n, o in _match(obs, truth):
                read = -1 if o is None or o.number is None else o.number
                err = np.nan if o is None or o.position is None else float(np.linalg.norm(o.position - p))
                rows.append((p[2], n, read, err))
    return np.array(rows, dtype=float)


@pytest.fixture(scope="module")
def scenes():
    return _run_scenes(777, (((0.5, 2.0), 16), ((2.0, 4.0), 24), ((4.0, 6.0), 8)))


@pytest.fixture(scope="module")
def mid_scenes(scenes):
    """Every 2-4 m sign of `scenes` and of a second seed: ~100 signs, so a 90 % target is measured
    to about ±3 %, not ±4 %."""
    more = _run_scenes(778, (((2.0, 4.0), 24),))
    both = np.vstack([scenes, more])
    return both[(both[:, 0] >= 2.0) & (both[:, 0] < 4.0)]


def test_reads_within_2m_meet_target(scenes):
    near = scenes[scenes[:, 0] < 2.0]
    assert len(near) >= 20
    assert (near[:, 2] == near[:, 1]).mean() >= 0.98


def test_position_within_2m_median_under_1cm(scenes):
    near = scenes[scenes[:, 0] < 2.0]
    assert np.nanmedian(near[:, 3]) <= 0.01


def test_position_2_to_4m_median_under_3cm_and_most_read(scenes):
    mid = scenes[(scenes[:, 0] >= 2.0) & (scenes[:, 0] < 4.0)]
    assert len(mid) >= 20
    assert np.nanmedian(mid[:, 3]) <= 0.03
    assert (mid[:, 2] == mid[:, 1]).mean() >= 0.65  # regression guard; the target is below


def test_reads_2_to_4m_meet_target(mid_scenes):
    assert len(mid_scenes) >= 80
    assert (mid_scenes[:, 2] == mid_scenes[:, 1]).mean() >= 0.90


def test_no_misreads_at_any_range(scenes):
    read = scenes[scenes[:, 2] > 0]
    assert (read[:, 2] == read[:, 1]).all(), read[read[:, 2] != read[:, 1]]


def test_harder_conditions_never_misread():
    """Gain 0.5–1.5, gamma, white balance, gradient, blur to 1.5 px, noise, JPEG 50–80: rejection is fine, misreads are not."""
    rng = np.random.default_rng(4242)
    total = wrong = 0
    for _ in range(16):
        left, right, truth = _scene(rng, (0.6, 5.0), int(rng.integers(1, 3)), hard=True)
        for p, n, o in _match(locate(left, right, CALIB, numbers=NUMBERS), truth):
            if o is not None and o.number is not None:
                total += 1
                wrong += o.number != n
    assert wrong == 0
    assert total >= 6  # and it still reads a fair share


def test_occluded_sign_is_still_found():
    rng = np.random.default_rng(99)
    p = np.array([0.0, 0.0, 1.2])
    # a grey post in front of the sign's right third
    post = Patch(np.full((40, 10, 3), (90, 100, 110), np.uint8), facing_camera([0.1, 0.0, 1.0]), 0.06, 0.5)
    left, right = render_stereo_pair(CALIB, [(NUMBERS[3], facing_camera(p, yaw=0.3, aim=True), 0.3)],
                                     rng=rng, extra_patches=[post])
    dets = detect_rings(left)
    uv = project_point(CALIB, p)
    near = [d for d in dets if np.hypot(d.center_px[0] - uv[0], d.center_px[1] - uv[1]) < 3.0]
    assert near, dets
    assert near[0].occluded > 0.05
    assert abs(near[0].radius_px - 0.15 * 420 / 1.2) < 4.0


def _disk(colour_bgr, size=128, ring=None, inner=(255, 255, 255), digits=False):
    import cv2
    img = np.zeros((size, size, 4), np.uint8)
    c = size // 2
    cv2.circle(img, (c, c), c - 1, (*colour_bgr, 255), -1, cv2.LINE_AA)
    if ring is not None:
        cv2.circle(img, (c, c), int(ring * c), (*inner, 255), -1, cv2.LINE_AA)
    if digits:
        cv2.line(img, (c - 20, c - 20), (c + 20, c + 20), (0, 0, 0, 255), 6)
    return img


@pytest.mark.parametrize("name,texture", [
    ("red plate", _disk((30, 30, 200), ring=0.76)),
    ("tomato", _disk((20, 40, 220))),
    ("violet disk, no ring", _disk((255, 0, 170))),
    ("violet ring, blank centre", _disk((255, 0, 170), ring=0.76)),
    ("pink napkin ring", _disk((180, 105, 255), ring=0.7)),
    ("blue jeans disk", _disk((140, 70, 30), ring=0.76)),
])
def test_distractors_give_no_number(name, texture):
    rng = np.random.default_rng(5)
    patches = [Patch(texture, facing_camera([x, y, z], yaw=0.3, aim=True), 0.3, 0.3)
               for x, y, z in ((-0.4, 0.0, 1.5), (0.3, 0.1, 2.5), (0.0, -0.2, 0.9))]
    left, right = render_stereo_pair(CALIB, [], background=_textured_background(rng), rng=rng,
                                     extra_patches=patches, conditions=Conditions(noise_sigma=2, jpeg_quality=85))
    assert all(d.number is None for d in detect(left, numbers=NUMBERS)), name
    assert all(o.number is None for o in locate(left, right, CALIB, numbers=NUMBERS)), name


def test_empty_scenes_have_no_detections():
    rng = np.random.default_rng(11)
    for _ in range(4):
        bg = _textured_background(rng)
        left, right = render_stereo_pair(CALIB, [], background=bg, rng=rng,
                                         conditions=Conditions(noise_sigma=3, jpeg_quality=70))
        assert locate(left, right, CALIB, numbers=NUMBERS) == []


def test_locate_rejects_mismatched_pairs():
    left = np.zeros((384, 512, 3), np.uint8)
    with pytest.raises(ValueError):
        locate(left, np.zeros((380, 512, 3), np.uint8), CALIB)
    with pytest.raises(ValueError):
        locate(np.zeros((200, 300, 3), np.uint8), np.zeros((200, 300, 3), np.uint8), CALIB)


def test_position_covariance_is_honest():
    """Squared Mahalanobis errors of the 3D points follow (or are below) χ²₃: median 2.37, p90 6.25."""
    rng = np.random.default_rng(2718)
    m2 = []
    for _ in range(14):
        z = rng.uniform(0.6, 4.0)
        u, v = rng.uniform(100, 412), rng.uniform(100, 284)
        p = np.array([(u - 255.5) * z / 420, (v - 191.5) * z / 420, z])
        left, right = render_stereo_pair(CALIB, [(NUMBERS[0], facing_camera(p, yaw=rng.uniform(-1, 1), aim=True), 0.3)],
                                         rng=rng, conditions=Conditions(noise_sigma=2, blur_sigma=rng.uniform(0, 0.7),
                                                                        jpeg_quality=85))
        for o in locate(left, right, CALIB, numbers=NUMBERS):
            if o.position is not None and np.linalg.norm(o.position - p) < 0.3:
                e = o.position - p
                assert np.all(np.linalg.eigvalsh(o.cov) > 0)
                m2.append(float(e @ np.linalg.solve(o.cov, e)))
    assert len(m2) >= 12
    assert 0.2 < np.median(m2) < 4.0
    assert np.percentile(m2, 90) < 12.0


def test_a_sign_partly_covered_by_a_nearer_sign_is_never_misread():
    """Regression (SIM, tests/sim scene): sign 9 partly behind sign 10 was read as 6. Whatever is
    read of a partly covered sign is its true number."""
    rng = np.random.default_rng(906)
    numbers = list(range(1, 16))
    for z in (2.4, 4.0):
        p = np.array([0.0, 0.0, z])
        r_far = 0.15 * 420 / z
        for ang in np.deg2rad([40, 90, 150, 270]):
            for cover in (0.1, 0.25, 0.4):  # how deep the nearer sign reaches into the far disk
                zn = z - 0.5
                d_px = r_far + 0.15 * 420 / zn - cover * 2 * r_far
                q = np.array([np.cos(ang) * d_px * zn / 420, np.sin(ang) * d_px * zn / 420, zn])
                signs = [(9, facing_camera(p, yaw=0.3, aim=True), 0.3), (10, facing_camera(q, aim=True), 0.3)]
                left, _ = render_stereo_pair(CALIB, signs, rng=rng, conditions=Conditions(noise_sigma=2, blur_sigma=0.6))
                uv, qv = project_point(CALIB, p), project_point(CALIB, q)
                for d in detect(left, numbers=numbers):
                    if np.hypot(d.center_px[0] - uv[0], d.center_px[1] - uv[1]) < 0.3 * r_far:
                        assert d.number in (None, 9), (z, np.rad2deg(ang), cover, d.number)
                    elif np.hypot(d.center_px[0] - qv[0], d.center_px[1] - qv[1]) < 0.3 * r_far:
                        assert d.number in (None, 10)
                    else:
                        assert d.number is None, d


@pytest.mark.parametrize("width_m", [0.01, 0.04])
def test_a_sign_whose_disk_is_not_wholly_visible_is_not_read(width_m):
    """Occlusion-aware reading: a post in front of the digits leaves a readable-looking part of the
    sign; it is refused (ocr.wholly_visible), never guessed."""
    from backend.vision import ocr
    rng = np.random.default_rng(31)
    numbers = list(range(1, 200))
    for z, off in ((1.2, 0.0), (2.5, 0.03)):
        post = Patch(np.full((40, 10, 3), (90, 100, 110), np.uint8), facing_camera([off, 0.0, z - 0.2]), width_m, 0.5)
        left, _ = render_stereo_pair(CALIB, [(88, facing_camera([0.0, 0.0, z], aim=True), 0.3)], rng=rng,
                                     extra_patches=[post], conditions=Conditions(noise_sigma=2))
        dets = detect(left, numbers=numbers)
        assert dets, "the covered sign is still detected (it is a landmark position even unread)"
        assert all(not ocr.wholly_visible(d) and d.number is None for d in dets)
        # The same sign without the post is read: the refusal is the occlusion's doing.
        clear, _ = render_stereo_pair(CALIB, [(88, facing_camera([0.0, 0.0, z], aim=True), 0.3)], rng=rng,
                                      conditions=Conditions(noise_sigma=2))
        assert [d.number for d in detect(clear, numbers=numbers)] == [88]


def test_blurred_signs_under_a_dark_gamma_are_seen_wholly():
    """Blur, a gamma above 1 and a violet-leaning colour cast thicken the ring's mask inwards,
    moving the white disk's edge out of the band its fit starts from; an unoccluded sign is still
    wholly visible (`detect.inner_edge_coverage`), so it may be read. (Counted on the band alone,
    8 of these 60 signs were refused as partly hidden.)"""
    from backend.vision import ocr
    rng = np.random.default_rng(4412)
    seen = whole = 0
    for _ in range(60):
        z = rng.uniform(2.5, 4.0)
        p = np.array([rng.uniform(-0.2, 0.2) * z, rng.uniform(-0.15, 0.15) * z, z])
        cond = dict(gamma=rng.uniform(1.2, 1.6), blur_sigma=rng.uniform(1.0, 1.5), noise_sigma=rng.uniform(2, 6),
                    jpeg_quality=int(rng.integers(55, 85)),
                    white_balance=tuple(rng.uniform([1.0, 0.8, 1.0], [1.2, 0.95, 1.2])))
        sign = (int(rng.integers(100, 1000)), facing_camera(p, yaw=rng.uniform(-0.9, 0.9), aim=True), 0.3)
        left, _ = render_stereo_pair(CALIB, [sign], rng=rng, conditions=cond)
        uv = project_point(CALIB, p)
        near = [d for d in detect(left) if np.hypot(d.center_px[0] - uv[0], d.center_px[1] - uv[1]) < 5]
        seen += bool(near)
        whole += bool(near) and ocr.wholly_visible(near[0])
    assert seen >= 57
    assert whole >= 0.95 * seen, (whole, seen)
