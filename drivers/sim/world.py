"""What the simulated robot's sensors see: the stereo camera's view of the room and the
floor tags under the RFID antennas.

Camera: the left camera's pose follows DESIGN.md's robot file (translate `base_to_pan`, pan
about z, tilt about y, translate `pan_to_camera`, optical axes z = head x, x = head -y,
y = head -z); it is written out here independently of `backend.localization.frames` so a
test can check the two agree. `RoomRenderer` ray-casts a textured room (two-colour carpet
tiles, walls with a wainscot, posters - red, orange, green and the signs' own violet - the tables and the
pantry as clutter, each eye from its own viewpoint so the background has true disparity) and
hands it, with every sign in view, to
`backend.vision.synth.render_stereo_pair`, which composites far to near (a nearer sign
hides a farther one; the thin sign posts belong to the room, behind every sign). Signs are
double-sided disks: the renderer draws whichever face the camera sees.

RFID (paper §4.1): a reader's 2.2 x 2.2 cm antenna, turned with the robot, reads a
2.8 x 2.8 cm tag when at least `FIELD_OVERLAP` of the antenna's area lies over the tag
(the field of a small loop antenna is confined to its footprint at ~2 cm reading distance).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from drivers.sim.demo import ANTENNA_SIZE, TAG_SIZE, map_bounds, wall_segments
from drivers.sim.route import pantry_corners

FIELD_OVERLAP = 0.5          # fraction of the antenna area over the tag for a read
TABLE_HEIGHT = 0.75          # m
PANTRY_HEIGHT = 0.90         # m
CEILING_HEIGHT = 2.8         # m
POST_WIDTH = 0.03            # m, the sign's post on the table
TEXEL = 0.01                 # m per texel of the baked floor and walls
MAX_SIGN_RANGE = 9.0         # m; farther signs are a few pixels and are not drawn

# Optical frame axes in the head frame (columns: optical x, y, z).
R_HEAD_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _pose(R: np.ndarray, t) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = t
    return M


def T_base_camera(pan: float, tilt: float, head: dict) -> np.ndarray:
    """4x4 left-camera optical frame in base_link from the robot file's `head`."""
    R = _rz(pan) @ _ry(tilt)
    t = np.asarray(head["base_to_pan"], float) + R @ np.asarray(head["pan_to_camera"], float)
    return _pose(R @ R_HEAD_OPTICAL, t)


def T_map_base(x: float, y: float, yaw: float) -> np.ndarray:
    return _pose(_rz(yaw), [x, y, 0.0])


def T_map_camera(pose, pan: float, tilt: float, head: dict) -> np.ndarray:
    return T_map_base(*pose) @ T_base_camera(pan, tilt, head)


def T_map_sign(table: dict) -> np.ndarray:
    """The sign frame of synth (x right and y up as seen from the front, z the front normal
    along `sign_yaw`) in map."""
    z = np.array([math.cos(table["sign_yaw"]), math.sin(table["sign_yaw"]), 0.0])
    y = np.array([0.0, 0.0, 1.0])
    return _pose(np.column_stack([np.cross(y, z), y, z]),
                 [table["x"], table["y"], table["sign_height"]])


@dataclass
class SignView:
    """One sign as the camera sees it (ground truth for tests and the log's consumers)."""
    number: int
    T_camera_sign: np.ndarray      # 4x4
    position: np.ndarray           # sign centre in the camera optical frame, m
    pixel: np.ndarray              # projected centre (u, v) in the left image
    radius_px: float
    in_image: bool                 # the centre projects inside the image
    occluded_by: list[int]         # nearer signs whose image overlaps this one's (partly hidden)


def _box_hit(o: np.ndarray, d: np.ndarray, lo, hi) -> np.ndarray:
    """Distance along rays d (N x 3) from o to the nearest face of an axis-aligned box that
    the rays enter (inf where they miss) - slab method."""
    tmin = np.zeros(d.shape[0])
    tmax = np.full(d.shape[0], np.inf)
    for axis in range(3):
        da = d[:, axis]
        da = np.where(np.abs(da) < 1e-12, 1e-12, da)
        inv = 1.0 / da
        t1 = (lo[axis] - o[axis]) * inv
        t2 = (hi[axis] - o[axis]) * inv
        np.maximum(tmin, np.minimum(t1, t2), out=tmin)
        np.minimum(tmax, np.maximum(t1, t2), out=tmax)
    return np.where((tmax >= tmin) & (tmin > 0.0), tmin, np.inf)


_BAKED: dict = {}     # (room box, seed) -> (floor image, wall images); read-only once baked


class RoomRenderer:
    """Draws the room for one map and camera calibration (see module doc)."""

    def __init__(self, map_file: dict, calib, seed: int = 0, background_scale: float = 0.4):
        """`seed` decorates the room (carpet pile, plaster, posters): one restaurant, one seed."""
        self.map = map_file
        self.calib = calib
        self.diameter = float(map_file.get("sign_diameter") or 0.30)
        self.scale = background_scale
        rng = np.random.default_rng(seed)
        # The room box: the walls' extent, or 1.5 m around everything when a map has none.
        self.room = map_bounds(map_file, margin=0.0 if wall_segments(map_file) else 1.5)
        self._pantry_box = None
        if map_file.get("pantry"):
            c = pantry_corners(map_file["pantry"])
            self._pantry_box = (np.array([c[:, 0].min(), c[:, 1].min(), 0.0]),
                                np.array([c[:, 0].max(), c[:, 1].max(), PANTRY_HEIGHT]), c)
        self._sign_textures: dict[tuple[int, int, int], np.ndarray] = {}
        # The decoration depends only on the room and `seed`: bake it once per process.
        key = (tuple(round(v, 6) for v in self.room), int(seed))
        if key not in _BAKED:
            if len(_BAKED) >= 4:
                _BAKED.pop(next(iter(_BAKED)))
            _BAKED[key] = (self._bake_floor(rng), self._bake_walls(rng))
        self._floor_img, self._wall_imgs = _BAKED[key]
        self._sign_tables = [t for t in map_file["tables"] if t.get("sign_height") is not None]
        self._T_map_signs = {t["number"]: T_map_sign(t) for t in self._sign_tables}
        # A table may carry its own sign size (the store's per-table `sign_diameter`).
        self._diameters = {t["number"]: float(t.get("sign_diameter") or self.diameter)
                           for t in self._sign_tables}
        w, h = calib.image_width, calib.image_height
        self._bw, self._bh = max(2, int(round(w * self.scale))), max(2, int(round(h * self.scale)))
        # Ray directions of the (rectified) left camera's pixels, at background resolution.
        K = np.array([[calib.fx, 0, calib.cx], [0, calib.fy, calib.cy], [0, 0, 1.0]])
        us = (np.arange(self._bw) + 0.5) / self.scale - 0.5
        vs = (np.arange(self._bh) + 0.5) / self.scale - 0.5
        uu, vv = np.meshgrid(us, vs)
        pix = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=0)
        self._rays_cam = (np.linalg.inv(K) @ pix).T               # N x 3 in rectified camera frame
        self._R_raw_rect = np.asarray(calib.R1).T                 # rectified -> raw left camera

    # ------------------------------------------------------------------ textures
    @staticmethod
    def _noise_texture(rng, n: int, contrast: float) -> np.ndarray:
        coarse = rng.normal(0, 1, (n // 16, n // 16)).astype(np.float32)
        fine = rng.normal(0, 1, (n, n)).astype(np.float32)
        tex = cv2.resize(coarse, (n, n), interpolation=cv2.INTER_CUBIC) * 0.6 + fine * 0.4
        return 1.0 + contrast * 0.25 * tex

    def _bake_floor(self, rng) -> np.ndarray:
        """The floor as an image, TEXEL m per pixel: 1 m carpet tiles in two colours (paper
        §4.1: carpets of two colours) with a pile texture."""
        x0, y0, x1, y1 = self.room
        w, h = int(math.ceil((x1 - x0) / TEXEL)) + 1, int(math.ceil((y1 - y0) / TEXEL)) + 1
        xx, yy = np.meshgrid(np.arange(w) * TEXEL, np.arange(h) * TEXEL)
        tile = ((np.floor(xx) + np.floor(yy)) % 2).astype(int)
        carpet = np.array([[120, 60, 45], [70, 90, 120]], np.float32)   # BGR: navy, rust
        tex = self._noise_texture(rng, 256, 0.6)
        pile = np.tile(tex, (h // 256 + 1, w // 256 + 1))[:h, :w]
        return carpet[tile] * pile[..., None]

    def _bake_walls(self, rng) -> list[np.ndarray]:
        """Each wall (south, east, north, west; `u` counter-clockwise along it) as an image up
        to the ceiling: a plaster colour, a darker wainscot with its rail, and posters - some
        red, orange and green disks among them, to tempt a colour segmenter."""
        x0, y0, x1, y1 = self.room
        lengths = [x1 - x0, y1 - y0, x1 - x0, y1 - y0]
        palette = [(40, 40, 200), (30, 120, 230), (60, 160, 60), (40, 200, 220), (150, 60, 60),
                   (30, 30, 170), (20, 20, 210)]
        plaster = np.array([190, 205, 215], np.float32)
        walls = []
        for length in lengths:
            w, h = int(math.ceil(length / TEXEL)) + 1, int(math.ceil(CEILING_HEIGHT / TEXEL)) + 1
            tex = self._noise_texture(rng, 256, 0.25)
            shade = np.tile(tex, (h // 256 + 1, w // 256 + 1))[:h, :w]
            img = np.empty((h, w, 3), np.float32)
            img[:] = plaster
            z = np.arange(h) * TEXEL
            img[z < 0.9] *= 0.62                                   # wainscot
            img[np.abs(z - 0.9) < 0.02] *= 0.4                     # its rail
            u = 0.6
            while u < length - 0.8:
                pw, pz = rng.uniform(0.4, 0.9), rng.uniform(1.1, 1.5)
                ph = rng.uniform(0.4, 0.7)
                colour = palette[int(rng.integers(len(palette)))]
                c0, c1 = int(u / TEXEL), int((u + pw) / TEXEL)
                r0, r1 = int(pz / TEXEL), int((pz + ph) / TEXEL)
                shape = rng.random()
                if shape < 0.35:
                    cv2.circle(img, ((c0 + c1) // 2, (r0 + r1) // 2), min(c1 - c0, r1 - r0) // 2,
                               colour, -1)
                elif shape < 0.5:
                    # A violet poster: the signs' own hue, but no ring - only shape tells them apart.
                    img[r0:r1, c0:c1] = (200, 30, 140)
                else:
                    img[r0:r1, c0:c1] = colour
                u += pw + rng.uniform(0.5, 1.6)
            walls.append(img * shade[..., None])
        return walls

    @staticmethod
    def _lookup(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Nearest texel of `img` (rows = v) at metric coordinates (u, v)."""
        i = np.clip((u / TEXEL).astype(np.int64), 0, img.shape[1] - 1)
        j = np.clip((v / TEXEL).astype(np.int64), 0, img.shape[0] - 1)
        return img[j, i]

    # ------------------------------------------------------------------ geometry
    def sign_views(self, T_map_cam: np.ndarray) -> list[SignView]:
        """Every sign in front of the camera within range, nearest first."""
        T_cam_map = np.linalg.inv(T_map_cam)
        c = self.calib
        views = []
        for table in self._sign_tables:
            T = T_cam_map @ self._T_map_signs[table["number"]]
            p = T[:3, 3]
            if p[2] < 0.3 or np.linalg.norm(p) > MAX_SIGN_RANGE:
                continue
            q = np.asarray(c.R1) @ p
            u, v = c.fx * q[0] / q[2] + c.cx, c.fy * q[1] / q[2] + c.cy
            r = c.fx * self._diameters[table["number"]] / 2 / q[2]
            if u < -r or v < -r or u > c.image_width + r or v > c.image_height + r:
                continue
            views.append(SignView(int(table["number"]), T, p, np.array([u, v]), float(r),
                                  bool(0 <= u < c.image_width and 0 <= v < c.image_height), []))
        views.sort(key=lambda s: float(np.linalg.norm(s.position)))
        # A nearer sign whose image overlaps this one's hides part of it (sign disks are the
        # only things drawn in front of others; tables are lower than every line of sight).
        for i, far in enumerate(views):
            for near in views[:i]:
                if np.linalg.norm(far.pixel - near.pixel) < far.radius_px + near.radius_px:
                    far.occluded_by.append(near.number)
        return views

    def background(self, T_map_cam: np.ndarray, eye: str) -> np.ndarray:
        """The room behind the signs for one eye at full resolution, BGR uint8."""
        R = T_map_cam[:3, :3] @ self._R_raw_rect
        o = T_map_cam[:3, 3].copy()
        if eye == "right":
            o = o + R @ np.array([self.calib.baseline, 0.0, 0.0])
        d = self._rays_cam @ R.T                                  # N x 3 in map
        n = d.shape[0]
        colour = np.empty((n, 3), np.float32)
        x0, y0, x1, y1 = self.room
        # Walls and ceiling: the ray leaves the room box.
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(d[:, 0] > 0, (x1 - o[0]) / d[:, 0], (x0 - o[0]) / d[:, 0])
            ty = np.where(d[:, 1] > 0, (y1 - o[1]) / d[:, 1], (y0 - o[1]) / d[:, 1])
            tz = np.where(d[:, 2] > 0, (CEILING_HEIGHT - o[2]) / d[:, 2],
                          np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf))
        tx = np.where(np.isfinite(tx) & (tx > 0), tx, np.inf)
        ty = np.where(np.isfinite(ty) & (ty > 0), ty, np.inf)
        t_best = np.minimum(np.minimum(tx, ty), tz)
        kind = np.where(t_best == tz, np.where(d[:, 2] < 0, 0, 1), np.where(t_best == tx, 2, 3))
        # Clutter: tables (cylinder side + top) and the pantry (box).
        obj = np.full(n, -1)
        # Ray bearings relative to the camera's heading, summarised per image column: an
        # object's angular extent then selects whole columns, not a scan of every ray.
        forward = R[:, 2]
        heading = math.atan2(forward[1], forward[0])
        rel_bearing = ((np.arctan2(d[:, 1], d[:, 0]) - heading + math.pi) % (2 * math.pi)
                       - math.pi).reshape(self._bh, self._bw)
        col_lo, col_hi = rel_bearing.min(axis=0), rel_bearing.max(axis=0)
        rows = np.arange(self._bh)[:, None] * self._bw

        def rays_towards(centre: float, half: float) -> np.ndarray:
            c = (centre - heading + math.pi) % (2 * math.pi) - math.pi
            cols = np.nonzero((col_hi >= c - half) & (col_lo <= c + half))[0]
            return (rows + cols[None, :]).ravel()

        cylinders = [(k, t["x"], t["y"], t["radius"], TABLE_HEIGHT)
                     for k, t in enumerate(self.map["tables"])]
        cylinders += [(-2, t["x"], t["y"], POST_WIDTH / 2, t["sign_height"])
                      for t in self._sign_tables]
        for k, cx, cy, radius, height in cylinders:
            # Only the rays whose bearing falls within the cylinder's angular extent, and only
            # cylinders not wholly behind the camera.
            dist = math.hypot(cx - o[0], cy - o[1])
            if (cx - o[0]) * forward[0] + (cy - o[1]) * forward[1] < -radius - 0.05:
                continue
            if dist <= radius:
                idx = np.arange(n)
            else:
                half = math.asin(min(1.0, radius / dist)) + 1e-3
                centre = math.atan2(cy - o[1], cx - o[0])
                idx = rays_towards(centre, half)
            if not len(idx):
                continue
            th = self._cylinder_hit(o, d[idx], cx, cy, radius, height)
            closer = th < t_best[idx]
            t_best[idx] = np.where(closer, th, t_best[idx])
            obj[idx] = np.where(closer, k, obj[idx])
        if self._pantry_box is not None:
            lo, hi, corners = self._pantry_box
            rel = corners - o[:2]
            centre = math.atan2(float(rel[:, 1].mean()), float(rel[:, 0].mean()))
            ang = np.arctan2(rel[:, 1], rel[:, 0])
            spread = float(np.max(np.abs((ang - centre + math.pi) % (2 * math.pi) - math.pi)))
            if bool(np.all(lo[:2] <= o[:2]) and np.all(o[:2] <= hi[:2])):
                idx = np.arange(n)
            else:
                idx = rays_towards(centre, spread + 1e-3)
            if len(idx):
                th = _box_hit(o, d[idx], lo, hi)
                closer = th < t_best[idx]
                t_best[idx] = np.where(closer, th, t_best[idx])
                obj[idx] = np.where(closer, 10_000, obj[idx])
        p = o + d * t_best[:, None]
        m = (kind == 0) & (obj < 0)
        if m.any():
            colour[m] = self._lookup(self._floor_img, p[m, 0] - x0, p[m, 1] - y0)
        m = (kind == 1) & (obj < 0)
        colour[m] = np.array([235, 240, 240], np.float32)
        for wall_kind in (2, 3):
            m = (kind == wall_kind) & (obj < 0)
            if not m.any():
                continue
            # Which wall (0 south, 1 east, 2 north, 3 west) and the coordinate along it,
            # running counter-clockwise round the room as in `_bake_walls`.
            if wall_kind == 2:
                idx = np.where(d[m, 0] > 0, 1, 3)
                u = np.where(idx == 1, p[m, 1] - y0, y1 - p[m, 1])
            else:
                idx = np.where(d[m, 1] > 0, 2, 0)
                u = np.where(idx == 0, p[m, 0] - x0, x1 - p[m, 0])
            col = np.empty((int(m.sum()), 3), np.float32)
            for wall in range(4):
                sel = idx == wall
                if sel.any():
                    col[sel] = self._lookup(self._wall_imgs[wall], u[sel], p[m, 2][sel])
            colour[m] = col
        m = (obj >= 0) & (obj < 10_000)
        if m.any():
            z = p[m, 2]
            # White cloth on top, a darker skirt on the side, lit from above.
            side_shade = 0.55 + 0.35 * np.clip(z / TABLE_HEIGHT, 0, 1)
            colour[m] = np.where((z > TABLE_HEIGHT - 1e-3)[:, None],
                                 np.array([225, 228, 232], np.float32),
                                 np.array([200, 205, 210], np.float32) * side_shade[:, None])
        colour[obj == -2] = np.array([90, 90, 95], np.float32)       # sign posts
        m = obj == 10_000
        colour[m] = np.where((p[m, 2] > PANTRY_HEIGHT - 1e-3)[:, None],
                             np.array([180, 185, 190], np.float32), np.array([140, 150, 155], np.float32))
        # Distance falloff of the ceiling lights: farther surfaces a little darker.
        colour *= (1.0 / (1.0 + 0.03 * np.minimum(t_best, 15.0)))[:, None]
        img = np.clip(colour, 0, 255).reshape(self._bh, self._bw, 3).astype(np.uint8)
        return cv2.resize(img, (self.calib.image_width, self.calib.image_height),
                          interpolation=cv2.INTER_LINEAR)

    @staticmethod
    def _cylinder_hit(o, d, cx, cy, r, height) -> np.ndarray:
        """Distance to a vertical cylinder of radius r from the floor to `height` (side or top)."""
        ox, oy = o[0] - cx, o[1] - cy
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (ox * d[:, 0] + oy * d[:, 1])
        c = ox * ox + oy * oy - r * r
        disc = b * b - 4 * a * c
        out = np.full(d.shape[0], np.inf)
        ok = (disc >= 0) & (a > 1e-12)
        with np.errstate(invalid="ignore", divide="ignore"):
            t_side = (-b - np.sqrt(np.where(ok, disc, 0))) / (2 * a)
        z_side = o[2] + t_side * d[:, 2]
        side = ok & (t_side > 0) & (z_side >= 0) & (z_side <= height)
        out = np.where(side, t_side, out)
        if o[2] > height:    # looking down onto the top
            with np.errstate(invalid="ignore", divide="ignore"):
                t_top = (height - o[2]) / d[:, 2]
            px, py = ox + t_top * d[:, 0], oy + t_top * d[:, 1]
            top = (d[:, 2] < 0) & (px * px + py * py <= r * r)
            out = np.where(top & (t_top < out), t_top, out)
        return out

    # ------------------------------------------------------------------ rendering
    def render(self, T_map_cam: np.ndarray, rng: np.random.Generator | None = None,
               conditions=None) -> tuple[np.ndarray, np.ndarray, list[SignView]]:
        """(left_bgr, right_bgr, signs in view) for the left camera at `T_map_cam`."""
        from backend.vision.synth import Patch, render_stereo_pair
        views = self.sign_views(T_map_cam)
        bgs = {eye: self.background(T_map_cam, eye) for eye in ("left", "right")}
        # The signs as synth patches with cached textures (rendering a sign costs more than
        # warping it); the texture size follows synth's rule, about twice the projected size.
        patches = [Patch(self._sign_texture(v.number, v.radius_px), v.T_camera_sign,
                         self._diameters[v.number], self._diameters[v.number], double_sided=True)
                   for v in views]
        left, right = render_stereo_pair(self.calib, [], background=lambda eye, shape: bgs[eye],
                                         rng=rng, conditions=conditions, extra_patches=patches)
        return left, right, views


    def _sign_texture(self, number: int, radius_px: float) -> np.ndarray:
        """The sign's texture for a sign of `radius_px` in the image, anti-aliased as synth does.

        synth.texture_px_for's rule (≥ 2 texels per image pixel, blurred by half a camera pixel's
        footprint so bilinear warping integrates instead of aliasing far signs), with the size
        rounded up to a power of two and the blur quantised to 0.25 texel so textures are cached.
        """
        from backend.vision.signs import render_sign
        from backend.vision.synth import texture_px_for
        projected = max(2.0 * float(radius_px), 1.0)
        tex_px, _ = texture_px_for(1.0, 1.0, projected)
        px = int(np.clip(2 ** math.ceil(math.log2(max(tex_px, 32))), 32, 1024))
        texels_per_px = px / projected
        sigma_q = int(round(4.0 * 0.5 * texels_per_px)) if texels_per_px > 1.0 else 0
        key = (number, px, sigma_q)
        if key not in self._sign_textures:
            base = self._sign_textures.get((number, px, 0))
            if base is None:
                base = cv2.cvtColor(render_sign(number, px), cv2.COLOR_RGBA2BGRA)
                self._sign_textures[(number, px, 0)] = base
            tex = base if sigma_q <= 1 else cv2.GaussianBlur(base, (0, 0), sigma_q / 4.0)
            self._sign_textures[key] = tex
        return self._sign_textures[key]


# ---------------------------------------------------------------------- RFID coverage
def _square(cx: float, cy: float, side: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    h = side / 2
    local = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    return local @ np.array([[c, s], [-s, c]]) + [cx, cy]


def overlap_fraction(antenna_xy, antenna_yaw: float, tag_xy, tag_yaw: float = 0.0,
                     antenna_size: float = ANTENNA_SIZE, tag_size: float = TAG_SIZE) -> float:
    """Fraction of the antenna's square area that lies over the tag's square."""
    # Relative to the tag centre, so the metre-scale map offset costs no precision.
    a = _square(antenna_xy[0] - tag_xy[0], antenna_xy[1] - tag_xy[1], antenna_size, antenna_yaw)
    b = _square(0.0, 0.0, tag_size, tag_yaw)
    return _polygon_area(_clip_convex(a, b)) / (antenna_size * antenna_size)


def _clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: `subject` clipped to the convex, counter-clockwise `clip`.
    (cv2.intersectConvexConvex returns areas above the smaller polygon's for some
    rotated squares, hence our own.)"""
    out = [tuple(p) for p in subject]
    for i in range(len(clip)):
        a, b = clip[i], clip[(i + 1) % len(clip)]
        edge = b - a
        inp, out = out, []
        if not inp:
            break
        def inside(p):
            return edge[0] * (p[1] - a[1]) - edge[1] * (p[0] - a[0]) >= 0.0
        for j in range(len(inp)):
            p, q = np.asarray(inp[j]), np.asarray(inp[(j + 1) % len(inp)])
            pin, qin = inside(p), inside(q)
            if pin:
                out.append(tuple(p))
            if pin != qin:
                d = q - p
                denom = edge[0] * d[1] - edge[1] * d[0]
                t = (edge[1] * (p[0] - a[0]) - edge[0] * (p[1] - a[1])) / denom
                out.append(tuple(p + t * d))
    return np.array(out).reshape(-1, 2)


def _polygon_area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2.0)


class RfidField:
    """Which map tag (if any) each floor reader of a robot has in its field."""

    def __init__(self, map_file: dict, robot_file: dict, threshold: float = FIELD_OVERLAP):
        self.tags = list(map_file.get("tags") or [])
        self.xy = np.array([[t["x"], t["y"]] for t in self.tags]).reshape(-1, 2)
        self.readers = {k: np.asarray(v, float) for k, v in robot_file["rfid_readers"].items()}
        self.threshold = threshold

    def reader_positions(self, pose) -> dict[str, np.ndarray]:
        x, y, yaw = pose
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        return {k: R @ v + [x, y] for k, v in self.readers.items()}

    def in_field(self, pose) -> dict[str, dict | None]:
        """reader -> the tag most covered by its antenna (>= threshold), or None."""
        out: dict[str, dict | None] = {}
        for name, p in self.reader_positions(pose).items():
            out[name] = None
            if not len(self.xy):
                continue
            d = np.linalg.norm(self.xy - p, axis=1)
            best = (self.threshold, None)
            for i in np.nonzero(d < (ANTENNA_SIZE + TAG_SIZE))[0]:
                f = overlap_fraction(p, pose[2], self.xy[i])
                if f >= best[0]:
                    best = (f, self.tags[int(i)])
            out[name] = best[1]
        return out
