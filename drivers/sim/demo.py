"""The demo restaurant: one fixture builder shared by the tests and the running service.

`demo_map()` returns a map in DESIGN.md's map-file format (metres, radians, `map` frame):
a 10 m x 8 m dining room, origin at its south-west corner, x east, y north.

- 14 round tables (numbers 1..14). Each carries a double-sided sign of `sign_diameter` at
  1.25-1.45 m; `sign_yaw` (the sign's normal) points at the room centre, so every sign is
  seen well off edge-on from the aisles.
- A pantry table against the north wall. `pantry.yaw` is the direction of the normal of its
  service face (the face the robot drives up to), like a sign's `sign_yaw`; `width` runs
  along that face, `depth` across it.
- The RFID tag grid on the floor in front of the service face, in the approach lane (paper
  §3, Fig. 6): 2.8 x 2.8 cm tags on a 5 cm pitch, every other row shifted by half a pitch so
  a 2.2 cm antenna crossing the grid at any lateral offset passes over tags. The paper's
  Fig. 16 reads (2 cm across, 5 cm along) are the same kind of staggered pattern.
- `walls` (an extra key the store keeps): the room outline as segments `[x0, y0, x1, y1]`
  in metres, the store's canonical form (`backend.store.maps.normalize_walls`); the
  simulator renders them and the route planner keeps clear of them. `wall_segments()`
  reads any of the shapes the store accepts.
- The tags store their map coordinates in `drivers/tag_format.py`'s record with the map id
  `tag_format.map_id_for(map["name"])`, so a tag from another restaurant is rejected.

`demo_robot(name)` returns a robot file (DESIGN.md) with the paper's reader offsets
(§3.2: l1 = 149.51 mm, l2 = 119.51 mm, d = 45 mm) and a head whose left camera sits 6 cm
off the head axis (§2.3), 12 cm stereo baseline. `write_demo_files(dir)` writes map.json,
robot.json and the ideal calib.yaml the robot file names.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

ROOM_WIDTH = 10.0   # m, along x
ROOM_DEPTH = 8.0    # m, along y

TAG_SIZE = 0.028          # m, square tag side (paper §4.1)
TAG_PITCH = 0.05          # m, centre-to-centre in a row and between rows
ANTENNA_SIZE = 0.022      # m, square reader antenna side (paper §4.1)

# Robot body used by the simulator and route planner (not part of the robot-file contract).
ROBOT_RADIUS = 0.22       # m

# Ideal calibration of the simulated stereo head (matches StereoCalibration.ideal()).
IMAGE_WIDTH, IMAGE_HEIGHT = 512, 384
FOCAL_PX = 420.0
BASELINE = 0.12


def _tag_uid(index: int) -> str:
    """A deterministic 7-byte NTAG21x-style UID (manufacturer byte 0x04 = NXP), upper-case hex."""
    body = (0x5AB1_0000_00 + index * 2654435761) & 0xFFFFFFFFFFFF
    return "04" + f"{body:012X}"


def pantry_tag_grid(pantry: dict, lane_half_width: float = 0.175, near: float = 0.15,
                    far: float = 0.80, pitch: float = TAG_PITCH) -> list[dict]:
    """Tags in front of the pantry's service face: rows every `pitch` from `near` to `far`
    metres out from the face, each row spanning +-`lane_half_width` across the lane, odd rows
    shifted by half a pitch (staggered, see module doc)."""
    px, py, yaw = pantry["x"], pantry["y"], pantry["yaw"]
    n = np.array([math.cos(yaw), math.sin(yaw)])          # outward normal of the service face
    along = np.array([-math.sin(yaw), math.cos(yaw)])     # along the face
    face = np.array([px, py]) + n * pantry["depth"] / 2.0
    tags = []
    rows = int(round((far - near) / pitch)) + 1
    for r in range(rows):
        out = near + r * pitch
        shift = 0.5 * pitch if r % 2 else 0.0
        k_max = int(math.floor((lane_half_width - shift) / pitch + 1e-9))
        k_min = -int(math.floor((lane_half_width + shift) / pitch + 1e-9))
        for k in range(k_min, k_max + 1):
            p = face + n * out + along * (k * pitch + shift)
            tags.append({"uid": _tag_uid(len(tags)), "x": round(float(p[0]), 4),
                         "y": round(float(p[1]), 4)})
    return tags


def wall_segments(map_file: dict) -> list[tuple[float, float, float, float]]:
    """The map's walls as (x0, y0, x1, y1) segments, from any shape the store accepts:
    [x0, y0, x1, y1], [[x0, y0], [x1, y1]], {"x0", "y0", "x1", "y1"}, or one closed
    outline [[x, y], ...]."""
    walls = map_file.get("walls") or []
    if len(walls) >= 3 and all(isinstance(p, (list, tuple)) and len(p) == 2
                               and all(isinstance(c, (int, float)) for c in p) for p in walls):
        pts = [tuple(map(float, p)) for p in walls]
        return [(*pts[i], *pts[(i + 1) % len(pts)]) for i in range(len(pts))]
    out = []
    for i, w in enumerate(walls):
        if isinstance(w, dict):
            seg = (w["x0"], w["y0"], w["x1"], w["y1"])
        elif isinstance(w, (list, tuple)) and len(w) == 2:
            seg = (*w[0], *w[1])
        elif isinstance(w, (list, tuple)) and len(w) == 4:
            seg = tuple(w)
        else:
            raise ValueError(f"wall {i} is not a segment [x0, y0, x1, y1]: {w!r}")
        out.append(tuple(float(c) for c in seg))
    return out


def map_bounds(map_file: dict, margin: float = 0.5) -> tuple[float, float, float, float]:
    """(x_min, y_min, x_max, y_max) of the walls (or of tables, tags and pantry), grown."""
    xs, ys = [], []
    for x0, y0, x1, y1 in wall_segments(map_file):
        xs += [x0, x1]
        ys += [y0, y1]
    if not xs:
        for item in list(map_file.get("tables") or []) + list(map_file.get("tags") or []):
            xs.append(float(item["x"]))
            ys.append(float(item["y"]))
        if map_file.get("pantry"):
            xs.append(float(map_file["pantry"]["x"]))
            ys.append(float(map_file["pantry"]["y"]))
    if not xs:
        raise ValueError("the map has no walls, tables, tags or pantry to bound it")
    return (min(xs) - margin, min(ys) - margin, max(xs) + margin, max(ys) + margin)


def demo_map() -> dict:
    """The demo dining room in the map-file format (see module doc)."""
    cx, cy = ROOM_WIDTH / 2, ROOM_DEPTH / 2
    # Two blocks of 2 x 3 tables either side of a 2 m central aisle that leads to the pantry,
    # cross aisles between the rows, and two small tables in the north corners.
    spots = [(x, y) for y in (1.35, 3.35, 5.35) for x in (1.45, 3.25, 6.75, 8.55)]
    spots += [(1.2, 7.05), (8.8, 7.05)]
    radii = [0.45, 0.40, 0.40, 0.45, 0.40, 0.45, 0.45, 0.40, 0.45, 0.40, 0.40, 0.45, 0.35, 0.35]
    heights = [1.25, 1.35, 1.45]
    tables = []
    for i, ((x, y), r) in enumerate(zip(spots, radii)):
        tables.append({
            "number": i + 1, "x": x, "y": y, "radius": r,
            "sign_height": heights[i % 3],
            "sign_yaw": round(math.atan2(cy - y, cx - x), 4),
        })
    # Square, so its footprint is the same whichever of width/depth a reader takes to run
    # along `yaw` (the store's validator and the dashboard disagree on that; see report).
    pantry = {"x": 5.0, "y": 7.45, "yaw": -math.pi / 2, "width": 0.9, "depth": 0.9}
    walls = [[0.0, 0.0, ROOM_WIDTH, 0.0], [ROOM_WIDTH, 0.0, ROOM_WIDTH, ROOM_DEPTH],
             [ROOM_WIDTH, ROOM_DEPTH, 0.0, ROOM_DEPTH], [0.0, ROOM_DEPTH, 0.0, 0.0]]
    return {
        "name": "Tableside demo dining room",
        "sign_diameter": 0.30,
        "tables": tables,
        "tags": pantry_tag_grid(pantry),
        "pantry": pantry,
        "walls": walls,
    }


def demo_robot(name: str = "robot-1") -> dict:
    """A robot file (DESIGN.md) for the simulated robot `name`."""
    l1, l2, d = 0.14951, 0.11951, 0.045   # paper §3.2, mm -> m
    return {
        "name": name,
        "wheel_radius": 0.05,
        "wheel_base": 0.30,
        "ticks_per_rev": 4096,
        "rfid_readers": {"left": [l2, d], "middle": [l1, 0.0], "right": [l2, -d]},
        # Pan axis 1.10 m above the robot centre; the left camera 5 cm ahead of the axis,
        # 6 cm to its left (paper §2.3: the camera is 6 cm off the head axis) and 5 cm up.
        "head": {"base_to_pan": [0.0, 0.0, 1.10], "pan_to_camera": [0.05, 0.06, 0.05]},
        "calibration": "calib.yaml",
        "map": "map.json",
    }


def ideal_calibration_matrices(width: int = IMAGE_WIDTH, height: int = IMAGE_HEIGHT,
                               fx: float = FOCAL_PX, baseline: float = BASELINE) -> dict:
    """K1, D1, K2, D2, R, T of an ideal rectified pair, as cv2.stereoCalibrate returns them
    (x_right = R x_left + T, so T = (-baseline, 0, 0))."""
    K = np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fx, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return {"image_width": width, "image_height": height, "K1": K, "D1": np.zeros((1, 5)),
            "K2": K.copy(), "D2": np.zeros((1, 5)), "R": np.eye(3),
            "T": np.array([[-baseline], [0.0], [0.0]])}


def ideal_calibration():
    """VISION's `StereoCalibration.ideal()` if it exists, else None."""
    try:
        from backend.vision.calibration import StereoCalibration
    except ImportError:
        return None
    return StereoCalibration.ideal(width=IMAGE_WIDTH, height=IMAGE_HEIGHT, fx=FOCAL_PX,
                                   baseline=BASELINE)


def write_calibration(path: Path) -> None:
    """The ideal calibration as OpenCV FileStorage YAML (DESIGN.md); through VISION's
    `StereoCalibration.save` when it exists so both sides agree on the file."""
    calib = ideal_calibration()
    if calib is not None:
        calib.save(str(path))
        return
    import cv2
    m = ideal_calibration_matrices()
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("image_width", int(m["image_width"]))
        fs.write("image_height", int(m["image_height"]))
        for key in ("K1", "D1", "K2", "D2", "R", "T"):
            fs.write(key, np.asarray(m[key], dtype=np.float64))
    finally:
        fs.release()


def write_demo_files(directory, name: str = "robot-1", map_file: dict | None = None) -> Path:
    """Write map.json, robot.json and calib.yaml into `directory`; returns the robot.json path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "map.json").write_text(json.dumps(map_file or demo_map(), indent=2))
    robot = demo_robot(name)
    (directory / "robot.json").write_text(json.dumps(robot, indent=2))
    write_calibration(directory / robot["calibration"])
    return directory / "robot.json"


def generate_log(outdir, seed: int, duration: float | None = None, **kw) -> dict:
    """A simulated sensor log of the demo restaurant; see `drivers.sim.generate.generate_log`."""
    from drivers.sim.generate import generate_log as _generate
    return _generate(outdir, seed, duration, **kw)
