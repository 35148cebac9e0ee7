"""A small physically-plausible stereo scene renderer with known ground truth.

Used by the vision tests and by the simulator to draw what the robot's stereo camera sees:
planar textured patches (the signs, distractors, occluders, textured walls) are warped by exact
homographies into both eyes of a calibrated pair, composited far-to-near over a background, then
the camera's imperfections are applied (gain, gamma, white balance, illumination gradient, blur,
sensor noise, JPEG). If the calibration is not already rectified, the rectified render is warped
into the raw (distorted, unrectified) images through the calibration's own rectification maps.

Frames: camera = the left camera's optical frame (x right, y down, z forward). A patch frame has
its centre at the origin, the patch in its x–y plane with x to the right and y up as seen from its
front, and its front normal along +z (towards a front viewer). `T_camera_patch` maps patch-frame
points into the camera frame. A sign is a double-sided disk whose back face is printed as an
unmirrored copy, so from behind it reads normally (see `signs`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import cv2
import numpy as np

from backend.vision.calibration import StereoCalibration
from backend.vision.signs import render_sign


def as_matrix4(T) -> np.ndarray:
    """A 4×4 homogeneous matrix from an SE3-like object (`.as_matrix()`, or `.R`/`.t`) or an array."""
    if hasattr(T, "as_matrix"):
        M = np.asarray(T.as_matrix(), dtype=np.float64)
    elif hasattr(T, "R") and hasattr(T, "t"):
        M = np.eye(4)
        M[:3, :3] = np.asarray(T.R, dtype=np.float64)
        M[:3, 3] = np.asarray(T.t, dtype=np.float64).reshape(3)
    else:
        M = np.asarray(T, dtype=np.float64)
        if M.shape == (3, 4):
            M = np.vstack([M, [0, 0, 0, 1]])
    if M.shape != (4, 4):
        raise ValueError("a pose must be an SE3, a (R, t) object or a 4x4 matrix")
    return M


def pose_matrix(R: np.ndarray, t) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return M


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def random_sign_in_view(rng: np.random.Generator, z_range: tuple[float, float],
                        spread: tuple[float, float]) -> tuple[int, np.ndarray]:
    """(a random table number 1–999, a random sign centre in the camera frame): depth uniform in
    `z_range` m, x and y uniform within ±spread·z (so the sign stays in a cone about the axis).
    Drawn in that order (number, z, x, y), as the scene loops of the tests draw them."""
    n = int(rng.integers(1, 1000))
    z = rng.uniform(*z_range)
    p = np.array([rng.uniform(-spread[0], spread[0]) * z, rng.uniform(-spread[1], spread[1]) * z, z])
    return n, p


def facing_camera(position, yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0,
                  aim: bool = False) -> np.ndarray:
    """T_camera_patch of a patch at `position` (camera frame) facing the camera, then turned.

    yaw turns the patch about its vertical axis (camera −y), pitch about its horizontal axis, roll
    in its plane. With all zero the patch's +z points along the camera's −z (or, with `aim`, at the
    camera's centre, so yaw is the angle between the sign's normal and the line of sight), its y up
    (towards camera −y) and x completing a right-handed frame.
    """
    if aim:
        z = -np.asarray(position, dtype=np.float64)
        z /= np.linalg.norm(z)
        up = np.array([0.0, -1.0, 0.0])
        y = up - (up @ z) * z
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        R0 = np.column_stack([x, y, z])
    else:
        R0 = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # patch x→cam x, y→−y (up), z→−z
    R = R0 @ rot_y(yaw) @ rot_x(pitch) @ rot_z(roll)
    return pose_matrix(R, position)


@dataclass
class Patch:
    """A planar textured rectangle: texture BGR or BGRA (alpha = cut-out), physical size in metres."""
    texture: np.ndarray
    T_camera_patch: object
    width_m: float
    height_m: float
    double_sided: bool = True
    antialias_sigma: float = 0.0  # texture-pixel blur before warping: the camera pixel's footprint


@dataclass
class Conditions:
    """Camera imperfections applied after geometry. Defaults: a clean, well-exposed image."""
    gain: float = 1.0
    gamma: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # B, G, R multipliers
    gradient: float = 0.0  # illumination falls by this fraction from one side to the other
    gradient_angle: float = 0.0
    blur_sigma: float = 0.0
    noise_sigma: float = 0.0  # gaussian sensor noise, in 8-bit counts
    jpeg_quality: int | None = None
    right_gain: float = 1.0  # the right eye's exposure relative to the left
    supersample: int = 1

    @classmethod
    def coerce(cls, value) -> "Conditions":
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            return cls(**value)
        raise TypeError("conditions must be a Conditions, a dict or None")


def harsh_conditions(rng: np.random.Generator) -> dict:
    """Random harsh camera conditions, as the reader's calibration and hard tests use them: gain
    0.5–1.5, gamma 0.6–1.6, colour casts, light gradients, blur 0.3–1.6 px, noise 1–7, JPEG 45–85."""
    return dict(gain=rng.uniform(0.5, 1.5), gamma=rng.uniform(0.6, 1.6), white_balance=tuple(rng.uniform(0.8, 1.2, 3)),
                gradient=rng.uniform(0, 0.4), gradient_angle=rng.uniform(0, 2 * np.pi), blur_sigma=rng.uniform(0.3, 1.6),
                noise_sigma=rng.uniform(1, 7), jpeg_quality=int(rng.integers(45, 85)))


def sign_patch(number: int, T_camera_sign, diameter_m: float, texture_px: int = 256,
               antialias_sigma: float = 0.0) -> Patch:
    rgba = render_sign(number, texture_px)
    bgra = cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA)
    return Patch(bgra, T_camera_sign, diameter_m, diameter_m, double_sided=True, antialias_sigma=antialias_sigma)


def texture_px_for(patch_size_m: float, depth_m: float, fx: float) -> tuple[int, float]:
    """(texture size, anti-alias sigma): about two texels per image pixel, pre-blurred so that bilinear
    warping integrates over the camera pixel's footprint instead of aliasing (poor man's mip-map)."""
    projected = fx * patch_size_m / max(depth_m, 0.05)
    tex = int(np.clip(np.ceil(2.0 * projected), 32, 1024))
    texels_per_px = tex / max(projected, 1.0)
    sigma = 0.5 * texels_per_px if texels_per_px > 1.0 else 0.0
    return tex, float(sigma)


def _patch_homography(patch: Patch, P: np.ndarray, R_rect: np.ndarray, front: bool) -> np.ndarray | None:
    """Texture pixel → image pixel homography for projection P (3×4) over rectified-left coordinates."""
    M = as_matrix4(patch.T_camera_patch)
    h_px, w_px = patch.texture.shape[:2]
    sx = patch.width_m / w_px
    sy = patch.height_m / h_px
    # texture (col j, row i) pixel centre → patch plane (x, y). Back faces are mirrored in x so the
    # (unmirrored) back print reads correctly from behind.
    xdir = 1.0 if front else -1.0
    A = np.array([[xdir * sx, 0.0, -xdir * patch.width_m / 2 + xdir * sx / 2],
                  [0.0, -sy, patch.height_m / 2 - sy / 2],
                  [0.0, 0.0, 0.0],
                  [0.0, 0.0, 1.0]])
    M_rect = np.eye(4)
    M_rect[:3, :3] = R_rect
    H = P @ M_rect @ M @ A
    return H


def _patch_corners_depth(patch: Patch, R_rect: np.ndarray) -> np.ndarray:
    M = as_matrix4(patch.T_camera_patch)
    hw, hh = patch.width_m / 2, patch.height_m / 2
    corners = np.array([[-hw, -hh, 0, 1], [hw, -hh, 0, 1], [hw, hh, 0, 1], [-hw, hh, 0, 1]]).T
    pts = (M @ corners)[:3]
    return (R_rect @ pts)[2]


def _default_background(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth mid-grey wall with low-contrast texture (identical in both eyes: at infinity)."""
    grey = rng.uniform(60, 190, size=(max(2, h // 32), max(2, w // 32), 1)).astype(np.float32)
    tint = rng.uniform(-20, 20, size=grey.shape[:2] + (3,)).astype(np.float32)
    bg = cv2.resize(grey + tint, (w, h), interpolation=cv2.INTER_CUBIC)
    bg += rng.normal(0, 6, size=(h, w, 3)).astype(np.float32)
    return np.clip(bg, 0, 255).astype(np.uint8)


def _background_pair(background, h: int, w: int, rng) -> tuple[np.ndarray, np.ndarray]:
    if background is None:
        bg = _default_background(h, w, rng)
        return bg, bg.copy()
    if callable(background):
        out = background
        try:
            left = out("left", (h, w))
            right = out("right", (h, w))
        except TypeError:
            left = out()
            right = left
    elif isinstance(background, (tuple, list)) and len(background) == 2:
        left, right = background
    else:
        left = right = background
    pair = []
    for img in (left, right):
        img = np.asarray(img)
        if img.ndim == 2:
            img = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2BGR)
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
        pair.append(np.ascontiguousarray(img[..., :3], dtype=np.uint8).copy())
    return pair[0], pair[1]


def _composite(image_f: np.ndarray, patch: Patch, H: np.ndarray, size: tuple[int, int]) -> None:
    tex = patch.texture
    if patch.antialias_sigma > 0.3:
        tex = cv2.GaussianBlur(tex, (0, 0), patch.antialias_sigma)
    if tex.ndim == 2:
        tex = cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR)
    if tex.shape[2] == 3:
        tex = np.dstack([tex, np.full(tex.shape[:2], 255, np.uint8)])
    # Premultiplied alpha so cut-out edges blend without dark or light fringes.
    a = tex[..., 3:4].astype(np.float32) / 255.0
    pm = np.dstack([tex[..., :3].astype(np.float32) * a, a[..., 0] * 255.0])
    warped = cv2.warpPerspective(pm, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=(0, 0, 0, 0))
    alpha = warped[..., 3:4] / 255.0
    image_f *= (1.0 - alpha)
    image_f += warped[..., :3]


def _apply_conditions(img_f: np.ndarray, cond: Conditions, rng: np.random.Generator, gain: float) -> np.ndarray:
    h, w = img_f.shape[:2]
    x = img_f / 255.0
    if cond.gamma != 1.0:
        x = np.power(np.clip(x, 0, 1), cond.gamma)
    x = x * (cond.gain * gain)
    x = x * np.asarray(cond.white_balance, np.float32).reshape(1, 1, 3)
    if cond.gradient:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        c, s = np.cos(cond.gradient_angle), np.sin(cond.gradient_angle)
        t = ((xx - w / 2) * c + (yy - h / 2) * s) / max(w, h) + 0.5
        x = x * (1.0 - cond.gradient * np.clip(t, 0, 1))[..., None]
    x = np.clip(x * 255.0, 0, 255)
    if cond.blur_sigma > 0:
        x = cv2.GaussianBlur(x, (0, 0), cond.blur_sigma)
    if cond.noise_sigma > 0:
        x = x + rng.normal(0, cond.noise_sigma, size=x.shape).astype(np.float32)
    out = np.clip(x + 0.5, 0, 255).astype(np.uint8)
    if cond.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(cond.jpeg_quality)])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


def render_patches(calib: StereoCalibration, patches: Sequence[Patch], background=None,
                   rng: np.random.Generator | None = None, conditions=None) -> tuple[np.ndarray, np.ndarray]:
    """Render planar patches into the raw left/right BGR images of `calib`."""
    rng = np.random.default_rng() if rng is None else rng
    cond = Conditions.coerce(conditions)
    w, h = calib.image_width, calib.image_height
    ss = max(1, int(cond.supersample))
    bg_l, bg_r = _background_pair(background, h, w, rng)
    R_rect = calib.R1
    outs = []
    for eye, bg, P in (("left", bg_l, calib.P1), ("right", bg_r, calib.P2)):
        S = np.diag([ss, ss, 1.0])
        Pss = S @ P
        Pss[0, 2] += (ss - 1) / 2.0  # pixel centres stay aligned when supersampling
        Pss[1, 2] += (ss - 1) / 2.0
        img = bg.astype(np.float32)
        if ss > 1:
            img = cv2.resize(img, (w * ss, h * ss), interpolation=cv2.INTER_LINEAR)
        order = []
        for p in patches:
            z = _patch_corners_depth(p, R_rect)
            if np.min(z) < 0.05:
                continue  # (partly) behind the camera: a real camera would not see it whole either
            order.append((float(np.mean(z)), p))
        order.sort(key=lambda item: -item[0])
        for _depth, p in order:
            M = as_matrix4(p.T_camera_patch)
            normal = M[:3, 2]
            front = float(normal @ (-M[:3, 3])) > 0.0
            if not front and not p.double_sided:
                continue
            H = _patch_homography(p, Pss, R_rect, front)
            _composite(img, p, H, (w * ss, h * ss))
        if ss > 1:
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        outs.append(img)
    left = _apply_conditions(outs[0], cond, rng, 1.0)
    right = _apply_conditions(outs[1], cond, rng, cond.right_gain)
    maps = calib.rectification_maps()
    if maps is not None:
        left, right = _unrectify(calib, left, right)
    return left, right


def _unrectify(calib: StereoCalibration, left: np.ndarray, right: np.ndarray):
    """Rectified renders → raw images, by mapping each raw pixel to its rectified position."""
    w, h = calib.image_width, calib.image_height
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    rect = calib._rectification()
    out = []
    for img, K, D, R, P in ((left, calib.K1, calib.D1, rect["R1"], rect["P1"]),
                            (right, calib.K2, calib.D2, rect["R2"], rect["P2"])):
        mapped = cv2.undistortPoints(pts, K, D, R=R, P=P).reshape(h, w, 2).astype(np.float32)
        out.append(cv2.remap(img, mapped[..., 0], mapped[..., 1], cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE))
    return out[0], out[1]


def render_stereo_pair(calib: StereoCalibration, signs, background=None, rng: np.random.Generator | None = None,
                       conditions=None, extra_patches: Sequence[Patch] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Render signs `[(number, T_camera_sign, diameter_m), ...]` (plus any extra patches: distractors,
    occluders, walls) into a stereo pair `(left_bgr, right_bgr)` of `calib`'s raw images.

    `background`: None (a textured grey wall at infinity), an image (used for both eyes), a
    `(left, right)` pair, or a callable `background(eye, (h, w)) -> image` so a simulator can draw its
    own room. `conditions`: a `Conditions` or a dict of its fields.
    """
    patches = []
    for item in signs:
        number, T, diameter = item
        M = as_matrix4(T)
        depth = max(float(M[2, 3]), 0.05)
        tex_px, sigma = texture_px_for(diameter, depth, calib.fx * max(1, Conditions.coerce(conditions).supersample))
        patches.append(sign_patch(number, M, float(diameter), tex_px, sigma))
    patches.extend(extra_patches)
    return render_patches(calib, patches, background=background, rng=rng, conditions=conditions)


def project_point(calib: StereoCalibration, p_camera, eye: str = "left") -> np.ndarray:
    """Pixel (u, v) in the rectified image of `eye` of a point in the (raw) left camera frame."""
    P = calib.P1 if eye == "left" else calib.P2
    X = calib.R1 @ np.asarray(p_camera, dtype=np.float64).reshape(3)
    x = P @ np.append(X, 1.0)
    return x[:2] / x[2]


def single_sign_samples(calib: StereoCalibration, seed: int, count: int, zmin: float = 0.6, zmax: float = 5.0):
    """Yield `(p_camera, left, right, uv)` for `count` stereo pairs of one random sign each, with known
    truth: anywhere in the view 80 px from the edges, zmin–zmax m, turned up to ±57°, under varied
    gain, gamma, noise, blur and JPEG. The data behind `locate.measurement_sigmas` (bench/vision.py
    --stereo-noise) and the test that its covariance is honest, generated one way for both."""
    rng = np.random.default_rng(seed)
    w, h = calib.image_width, calib.image_height
    for _ in range(count):
        z = rng.uniform(zmin, zmax)
        u, v = rng.uniform(80, w - 80), rng.uniform(80, h - 80)
        p = np.array([(u - calib.cx) * z / calib.fx, (v - calib.cy) * z / calib.fy, z])
        cond = Conditions(gain=rng.uniform(0.6, 1.4), gamma=rng.uniform(0.8, 1.25), noise_sigma=rng.uniform(0, 5),
                          blur_sigma=rng.uniform(0, 1.0), jpeg_quality=int(rng.integers(60, 95)),
                          right_gain=rng.uniform(0.9, 1.1))
        sign = (int(rng.integers(1, 1000)), facing_camera(p, yaw=rng.uniform(-1.0, 1.0), aim=True), 0.3)
        left, right = render_stereo_pair(calib, [sign], rng=rng, conditions=cond)
        yield p, left, right, project_point(calib, p)
