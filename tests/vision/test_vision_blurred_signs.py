"""A sign blurred past what the reader was calibrated for is refused, never read as another number.

The robot simulator blurs signs by 2–4 px while the head or the body turns (drivers/sim/body.py);
its frames had blurred 4s, 5s and 6s read as confident 6s and 8s (a blob of ink fits the blurred
"8" best). These scenes render that on purpose: small signs (15–22 px), blur 1.2–3 px, noise and
JPEG, with numbers whose digits blur into each other. Seeds of their own.
"""
from __future__ import annotations

import numpy as np

from backend.vision.calibration import StereoCalibration
from backend.vision.locate import locate
from backend.vision.synth import facing_camera, render_stereo_pair

CALIB = StereoCalibration.ideal()
NUMBERS = (3, 4, 5, 6, 9, 10, 40, 60, 38, 83, 56, 65, 69, 96)


def test_blurred_small_signs_are_read_right_or_not_at_all():
    wrong, read = [], 0
    for n in NUMBERS:
        for blur in (1.2, 1.6, 2.2, 3.0):
            for z in (2.9, 3.4, 3.9):
                rng = np.random.default_rng([n, int(blur * 10), int(z * 10), 31])
                T = facing_camera([rng.uniform(-0.4, 0.4), rng.uniform(-0.2, 0.2), z], yaw=rng.uniform(-0.6, 0.6),
                                  aim=True)
                left, right = render_stereo_pair(CALIB, [(n, T, 0.3)], rng=rng,
                                                 conditions=dict(blur_sigma=blur, noise_sigma=2.5, jpeg_quality=75))
                for o in locate(left, right, CALIB, numbers=list(range(1, 100))):
                    if o.number is not None:
                        read += 1
                        if o.number != n:
                            wrong.append((n, blur, z, o.number, round(o.radius_px, 1)))
    assert wrong == [], f"blurred signs misread: {wrong}"
    assert read >= 20, "the sharper of these signs (1.2 px at 2.9 m) should still be read"
