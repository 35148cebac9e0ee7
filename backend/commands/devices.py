"""Device commands: `tableside tag-write` (program a floor tag) and `tableside record` (sensor log)."""
from __future__ import annotations

import json
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path

from backend.commands import CliError, emit

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser("tag-write", help="write a floor tag's map coordinates through a PN532 reader")
    p.add_argument("--port", required=True, help="serial port or URL of the PN532 (pty path, /dev/ttyUSB0, socket://...)")
    p.add_argument("--map-id", required=True,
                   help="map id 0..65535, or a map name (its id is CRC-16/XMODEM of the name)")
    p.add_argument("--x", required=True, type=float, help="tag x in the map frame, metres")
    p.add_argument("--y", required=True, type=float, help="tag y in the map frame, metres")
    p.add_argument("--wait", type=float, default=5.0,
                   help="seconds to wait for a tag on the reader (0: look once)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_tag_write)

    p = subparsers.add_parser("record", help="record a device set (real or simulated) to a sensor log")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--config", help="device config JSON (see drivers.devices)")
    source.add_argument("--sim", action="store_true",
                        help="record one robot of the simulated restaurant through its emulated devices "
                             "(with truth lines, map.json and calib.yaml)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed (with --sim)")
    p.add_argument("--no-camera", action="store_true", help="with --sim: serial devices only (no rendering)")
    p.add_argument("--out", required=True, help="log directory to create")
    p.add_argument("--duration", type=float, default=None, help="seconds to record (default: until Ctrl-C)")
    p.add_argument("--robot", default=None,
                   help="robot.json to store with the log, with the calibration and map it names "
                        "(required with --config)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_record)


def _map_id(text: str) -> int:
    from drivers.tag_format import map_id_for

    text = text.strip()
    if not text:
        raise CliError("--map-id must not be empty")
    if text.lstrip("-").isdigit():
        value = int(text)
        if not 0 <= value <= 0xFFFF:
            raise CliError(f"--map-id {value} is outside 0..65535")
        return value
    return map_id_for(text)


def cmd_tag_write(args) -> int:
    import serial

    from drivers import tag_format
    from drivers.pn532 import PN532Client
    from drivers.transport import ProtocolError, check_url, describe_open_error

    map_id = _map_id(args.map_id)
    for axis, value in (("x", args.x), ("y", args.y)):
        if not math.isfinite(value):
            raise CliError(f"--{axis} must be a finite number of metres")
    if not (math.isfinite(args.wait) and args.wait >= 0):
        # NaN never reaches a deadline (it waited for ever); inf is not a number of seconds either
        raise CliError(f"--wait must be a finite number of seconds, 0 or more, got {args.wait:g}")
    try:
        block = tag_format.encode_record(map_id, args.x, args.y)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    try:
        # Exclusive: writing a tag while the service polls the same reader would garble both.
        port = serial.serial_for_url(check_url(args.port), baudrate=115200, timeout=0.01, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise CliError(f"cannot open the PN532 at {args.port}: {describe_open_error(exc)}") from None
    try:
        client = PN532Client(port, ack_timeout=0.2, reply_timeout=0.5)
        try:
            client.setup()
            client.firmware_version()
        except ProtocolError as exc:
            raise CliError(f"no PN532 answering on {args.port}: {exc}") from None
        deadline = time.monotonic() + args.wait
        target = None
        while target is None:
            try:
                target = client.list_target()
            except ProtocolError:
                target = None
            if target is None:
                if time.monotonic() >= deadline:
                    raise CliError(f"no tag on the reader within {args.wait:g} s; place the tag on the antenna")
                time.sleep(0.05)
        try:
            previous = tag_format.decode_record(client.read(tag_format.USER_PAGE))
            previous_info = {"map_id": previous.map_id, "x": previous.x, "y": previous.y}
        except tag_format.TagRecordError as exc:
            previous_info = {"reason": exc.reason.value}  # blank or foreign: nothing of ours lost
        except ProtocolError:
            previous_info = None
        try:
            client.write_block(tag_format.USER_PAGE, block, verify=True)
            record = tag_format.decode_record(client.read(tag_format.USER_PAGE))
        except (ProtocolError, tag_format.TagRecordError) as exc:
            raise CliError(f"writing tag {target.uid_hex} failed: {exc}; the tag may be locked or moved") from None
    finally:
        port.close()
    result = {"uid": target.uid_hex, "map_id": record.map_id, "x": record.x, "y": record.y,
              "pages": list(range(tag_format.USER_PAGE, tag_format.USER_PAGE + 4)), "previous": previous_info}
    emit(result, args.json, f"tag {target.uid_hex}: map {record.map_id}, ({record.x:.3f}, {record.y:.3f}) m")
    return 0


def cmd_record(args) -> int:
    from drivers.log import LOG_NAME

    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise CliError("--duration must be a positive number of seconds")
    if args.seed < 0:
        raise CliError(f"--seed must be a non-negative integer, got {args.seed}")
    out = Path(args.out)
    if (out / LOG_NAME).exists():
        raise CliError(f"{out} already holds a log; choose a new directory")
    if args.sim:
        return _record_sim(args, out)
    from drivers.devices import DeviceSet

    try:
        config = json.loads(Path(args.config).read_text(encoding="utf-8"))
    except OSError as exc:
        raise CliError(f"cannot read {args.config}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise CliError(f"{args.config} is not JSON: {exc}") from None
    try:
        devices = DeviceSet.from_config(config)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if not devices.drivers:
        raise CliError(f"{args.config} configures no devices")
    if not args.robot:
        raise CliError("--robot ROBOT.json is needed with --config: a sensor log holds the robot file "
                       "(and the calibration and map it names) so that it can be replayed")
    robot, files = _robot_with_its_files(Path(args.robot))
    return _run_recording(args, out, devices, robot, files=files)


def _robot_with_its_files(path: Path) -> tuple[dict, dict[str, bytes]]:
    """The robot file and copies of the files it names (`calibration`, `map`), stored beside
    robot.json in the log (DESIGN.md: "a directory holding robot.json, its files, and
    log.jsonl"). Names resolve against the robot file's folder; in the log each file keeps
    its own name and robot.json is rewritten to it. A named file that is missing is refused
    now, not discovered at replay after an hour of recording."""
    try:
        robot = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise CliError(f"cannot read robot file {path}: {exc}") from None
    if not isinstance(robot, dict):
        raise CliError(f"robot file {path} must hold a JSON object")
    files: dict[str, bytes] = {}
    for key in ("calibration", "map"):
        name = robot.get(key)
        if not name:
            log.warning("robot file %s names no %s: the log will replay without it", path, key)
            continue
        if not isinstance(name, str):
            raise CliError(f"robot file {path}: {key!r} must be a file name, got {name!r}")
        source = (path.parent / name)
        try:
            content = source.read_bytes()
        except OSError as exc:
            raise CliError(f"robot file {path} names {key} {name!r}, which cannot be read: "
                           f"{exc.strerror or exc}") from None
        stored = Path(name).name
        if stored in files or stored in ("robot.json", "log.jsonl"):
            raise CliError(f"robot file {path}: {key} file name {stored!r} clashes with another file of the log")
        files[stored] = content
        robot[key] = stored
    return robot, files


def _record_sim(args, out: Path) -> int:
    from drivers.events import Truth, WheelTicks
    from drivers.sim.demo import demo_map, demo_robot, write_calibration
    from drivers.sim.restaurant import SimRestaurant

    map_file = demo_map()
    robot = demo_robot("robot-1")
    sim = SimRestaurant(map_file, robots=["robot-1"], seed=args.seed)
    sim.start()
    try:
        if args.no_camera:
            from drivers.devices import DeviceSet

            devices = DeviceSet.from_config(sim.device_config("robot-1"))
        else:
            devices = sim.robot("robot-1").devices

        def truth(event, writer):
            # A simulated log carries the truth (DESIGN.md), stamped on the device clock.
            if isinstance(event, WheelTicks):
                x, y, yaw = sim.truth_at("robot-1", event.t)
                writer.write(Truth(event.t, x, y, yaw))

        files = {"map.json": json.dumps(map_file, indent=2)}
        # Up front, as the --config path does: a recording stopped by a signal (docker stop) or a
        # crash is still a log replay can read.
        out.mkdir(parents=True, exist_ok=True)
        write_calibration(out / robot.get("calibration", "calib.yaml"))
        return _run_recording(args, out, devices, robot, files=files, tap=truth)
    finally:
        sim.close()


def _run_recording(args, out: Path, devices, robot, files=None, tap=None) -> int:
    from drivers.devices import record
    from drivers.log import LogWriter

    stop = threading.Event()
    in_main = threading.current_thread() is threading.main_thread()
    # Ctrl-C and SIGTERM (what docker stop and systemd send) end the recording the same way:
    # devices closed, the log flushed, the summary printed.
    previous = ({sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
                if in_main else None)
    writer = LogWriter(out, robot_file=robot, files=files)
    started = time.monotonic()
    try:
        devices.start()
        on_event = (lambda event: tap(event, writer)) if tap else None
        counts = record(devices, writer, duration=args.duration, stop=stop, on_event=on_event)
        health = devices.health()
    finally:
        devices.close()
        writer.close()
        for sig, handler in (previous or {}).items():
            signal.signal(sig, handler)
    result = {"out": str(out), "seconds": round(time.monotonic() - started, 3), "lines": counts,
              "devices": {name: {"connected": h["connected"], "frames": h["frames"], "errors": h["errors"],
                                 "last_error": h.get("last_error")}
                          for name, h in health.items()}}
    for name, h in health.items():
        if not h["frames"]:  # the log is still valid, but the user should know it lacks a device
            print(f"warning: {name} delivered nothing: {h.get('last_error') or 'no reply'}", file=sys.stderr)
    emit(result, args.json, f"recorded {sum(counts.values())} lines to {out}: {counts}")
    return 0
