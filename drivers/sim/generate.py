"""Sensor logs from the simulator, faster than real time and without ptys.

`generate_log(outdir, seed)` drives one robot through a full service route (a random free
start, a few tables, then straight over the pantry's tag grid) and writes a sensor-log
directory in DESIGN.md's format through `drivers.log.LogWriter`: robot.json, map.json,
calib.yaml, log.jsonl (wheels and truth at 50 Hz, gyro at 50 Hz, head at 20 Hz, each floor
reader polled at 20 Hz, stereo pairs at 5 Hz as PNG under frames/) and `sim.json`, the
simulator's own record of the run (seed, the true drive and sensor errors, when the robot
reached each goal) for evaluation. The same seed gives the same directory, byte for byte.

Sensor rates match the real drivers: the log is what a recording of the live restaurant
would hold, minus the timing jitter of real serial ports.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from drivers.events import GyroYaw, HeadAngles, StereoFrame, TagRead, Truth, WheelTicks
from drivers.log import LOG_NAME, LogWriter
from drivers.sim.body import DIFFICULTIES, SimBody
from drivers.sim.demo import demo_map, demo_robot, ideal_calibration, write_calibration
from drivers.sim.world import RoomRenderer

PHYSICS_HZ = 100


class LogExistsError(FileExistsError):
    """The output directory already holds a sensor log."""


def _every(rate_hz: float) -> int:
    if rate_hz <= 0:
        raise ValueError(f"sensor rates must be positive, got {rate_hz}")
    return max(1, int(round(PHYSICS_HZ / rate_hz)))


def generate_log(outdir: str | os.PathLike, seed: int, duration: float | None = None, *,
                 map_file: dict | None = None, robot_name: str = "robot-1",
                 n_tables: int = 2, start=None, frame_rate: float = 5.0,
                 wheel_rate: float = 50.0, gyro_rate: float = 50.0, head_rate: float = 20.0,
                 rfid_rate: float = 20.0, rfid_miss: float | None = None, image_ext: str = ".png",
                 max_duration: float = 600.0, overwrite: bool = False,
                 difficulty: str = "normal", route=None, room_seed: int = 0) -> dict:
    """Write a simulated sensor log to `outdir`; returns a summary (also in sim.json).

    `duration`: seconds of robot time; None runs until the route's pantry stop is over
    (capped by `max_duration`); a duration longer than the route plans the next one.
    `start`: (x, y, yaw) or None for a random free start drawn from `seed`.
    `route`: table numbers to serve in order before the pantry (else `n_tables` at random).
    `room_seed`: the room's decoration (posters, carpet); the same restaurant every run by
    default, as in the paper's 60 runs in one room.
    `rfid_miss`: chance that a poll misses a tag that is in the field (collisions, detuning);
    default 0.05, or 0.2 when hard.
    `difficulty`: "normal", or "hard" for conditions past the easy case: a slippery floor with
    slip bursts, three times the gyro drift, noisy, badly lit, JPEG-compressed frames with more
    motion blur, and readers that miss a fifth of their polls.
    """
    if difficulty not in DIFFICULTIES:
        raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {difficulty!r}")
    if rfid_miss is None:
        rfid_miss = 0.2 if difficulty == "hard" else 0.05
    if not 0.0 <= rfid_miss <= 1.0:
        raise ValueError(f"rfid_miss must be a probability, got {rfid_miss!r}")
    outdir = Path(outdir)
    if (outdir / LOG_NAME).exists():
        if not overwrite:
            raise LogExistsError(f"{outdir} already holds a sensor log ({LOG_NAME}); "
                                 "choose an empty directory or pass overwrite=True")
        (outdir / LOG_NAME).unlink()
        for f in (outdir / "frames").glob("*") if (outdir / "frames").is_dir() else []:
            f.unlink()
    if duration is not None and not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
    map_file = map_file if map_file is not None else demo_map()
    robot = demo_robot(robot_name)
    calib = ideal_calibration()
    if calib is None:
        raise RuntimeError("backend.vision.calibration is needed to render the camera")
    rng = np.random.default_rng(seed)
    body = SimBody(map_file, robot, rng, start=start, n_tables=n_tables,
                   loop=duration is not None, difficulty=difficulty, route=route)
    renderer = RoomRenderer(map_file, calib, seed=room_seed)
    sensor_rng = np.random.default_rng([seed, 1])
    dt = 1.0 / PHYSICS_HZ
    n_wheel, n_gyro, n_head = _every(wheel_rate), _every(gyro_rate), _every(head_rate)
    n_rfid, n_frame = _every(rfid_rate), _every(frame_rate)
    readers = sorted(robot["rfid_readers"])
    limit = duration if duration is not None else max_duration
    steps = int(round(limit * PHYSICS_HZ))

    writer = LogWriter(outdir, robot_file=robot,
                       files={"map.json": json.dumps(map_file, indent=2)},
                       image_ext=image_ext)
    write_calibration(outdir / robot["calibration"])
    frames = 0
    try:
        for k in range(steps + 1):
            t = round(k * dt, 6)
            if k:
                body.step(dt)
            if k % n_wheel == 0:
                left, right = body.drive.encoder_ticks()
                writer.write(WheelTicks(t, left, right))
                x, y, yaw = body.pose()
                writer.write(Truth(t, x, y, yaw))
            if k % n_gyro == 0:
                writer.write(GyroYaw(t, body.gyro.read()))
            if k % n_head == 0:
                pan, tilt = body.head.read()
                writer.write(HeadAngles(t, pan, tilt))
            if k % n_rfid == 0:
                for reader, tag in body.tags_in_field().items():
                    if tag is not None and sensor_rng.random() >= rfid_miss:
                        # The tag stores millimetres (drivers/tag_format.py).
                        writer.write(TagRead(t, reader, tag["uid"], round(tag["x"] * 1000) / 1000,
                                             round(tag["y"] * 1000) / 1000))
            if k % n_frame == 0:
                frame_rng = np.random.default_rng([seed, 2, frames])
                left_img, right_img, _ = renderer.render(
                    body.camera_pose(), rng=frame_rng,
                    conditions=body.camera_conditions(frame_rng, calib.fx))
                writer.write(StereoFrame(t, left_img, right_img))
                frames += 1
            if duration is None and body.follower.done:
                break
    finally:
        writer.close()
    summary = {
        "seed": seed,
        "robot": robot_name,
        "difficulty": difficulty,
        "slip_bursts": body.drive.bursts,
        "duration": round(body.t, 6),
        "start": {"x": body.start_pose[0], "y": body.start_pose[1], "yaw": body.start_pose[2]},
        "route": [asdict(a) for a in body.arrivals],
        "pantry_stop": next(({"t": a.t, "x": a.x, "y": a.y, "yaw": a.yaw}
                             for a in body.arrivals if a.label == "pantry"), None),
        "truth_parameters": {
            "wheel_radius_left": body.drive.truth.wheel_radius_left,
            "wheel_radius_right": body.drive.truth.wheel_radius_right,
            "wheel_base": body.drive.truth.wheel_base,
            "gyro_zero": body.gyro.zero, "gyro_scale_error": body.gyro.scale_error,
            "head_pan_offset": body.head.pan_offset, "head_tilt_offset": body.head.tilt_offset,
        },
        "rates_hz": {"wheels": PHYSICS_HZ / n_wheel, "gyro": PHYSICS_HZ / n_gyro,
                     "head": PHYSICS_HZ / n_head, "rfid": PHYSICS_HZ / n_rfid,
                     "stereo": PHYSICS_HZ / n_frame},
        "counts": dict(sorted(writer.counts.items())),
    }
    (outdir / "sim.json").write_text(json.dumps(summary, indent=2))
    return summary
