"""Close signs turned far from the camera: the sign's centre is found under strong perspective and
the number is read from a projective rectification, or refused — never read short of a digit.

At 0.55-0.85 m turned 55-65°, the image of a sign's centre lies 10-25 px from its outer ellipse's
centre (½·a·√(a² − b²)/f). Reading around the ellipse's centre dropped the leading digit ("121"
read as "21", "171" as "71"; an adversarial grid on 2026-12-15).
"""
from __future__ import annotations

import numpy as np
import pytest

from backend.vision.calibration import StereoCalibration
from backend.vision.locate import locate
from backend.vision.synth import facing_camera, project_point, render_stereo_pair

CAMERAS = {"512x384 f420": StereoCalibration.ideal(),
           "1280x720 f900": StereoCalibration.ideal(1280, 720, 900.0, 0.20)}


@pytest.mark.parametrize("camera", sorted(CAMERAS))
def test_close_oblique_off_axis_signs_are_centred_and_read_right_or_not_at_all(camera):
    calib = CAMERAS[camera]
    wrong, read, centre_errors = [], 0, []
    for n in (121, 747, 181, 606):
        for z in (0.6, 0.8):
            for side, yaw_deg in ((-1, 62), (1, -62), (1, -50)):
                rng = np.random.default_rng([n, int(z * 100), side + 1, yaw_deg + 90, 41])
                r = 0.15 * calib.fx / z
                u = calib.cx + side * (calib.image_width / 2 - 0.8 * r - 6)
                p = np.array([(u - calib.cx) * z / calib.fx, -0.04 * z, z])
                T = facing_camera(p, yaw=np.deg2rad(yaw_deg), pitch=-0.12, aim=True)
                left, right = render_stereo_pair(calib, [(n, T, 0.30)], rng=rng,
                                                 conditions=dict(blur_sigma=0.4, noise_sigma=1.5, jpeg_quality=90))
                uv = project_point(calib, p)
                obs = locate(left, right, calib)
                o = min(obs, key=lambda o: np.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1]), default=None)
                assert o is not None, f"{n} at {z} m turned {yaw_deg} deg not detected"
                # relative to the sign's size (a 1280x720 sign this close is found on the halved image)
                centre_errors.append(float(np.hypot(o.center_px[0] - uv[0], o.center_px[1] - uv[1])) / r)
                if o.number is not None:
                    read += 1
                    if o.number != n:
                        wrong.append((n, z, yaw_deg, o.number))
    assert wrong == [], f"misread: {wrong}"
    assert max(centre_errors) < 0.025, f"centre errors (fraction of the radius): {np.round(centre_errors, 3)}"
    assert read >= len(centre_errors) // 2, f"only {read} of {len(centre_errors)} close signs read"
