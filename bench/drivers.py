"""Device bench: frames decoded per second per codec, and latency from an emulated device's
bytes to a driver event over a pty, and on to a published pose through the ENGINE pipeline.

Peers measured in the same run:
- adafruit-circuitpython-pn532's own frame parser (`PN532._read_frame`) for the PN532 codec;
- basicmicro's CRC-16 (its table-driven `crc_update`, the only per-reply work it does) for
  the RoboClaw codec, which additionally parses and validates the reply;
- a bare pyserial read over the same kind of pty (an echo, no protocol) for the latencies.

Run: .venv/bin/python bench/drivers.py [--frames N] [--samples N]
"""
from __future__ import annotations

import argparse
import os
import statistics
import struct
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import serial  # noqa: E402

from drivers import bno055 as bn  # noqa: E402
from drivers import dynamixel as dx  # noqa: E402
from drivers import pn532 as pn  # noqa: E402
from drivers import roboclaw as rc  # noqa: E402
from drivers import tag_format  # noqa: E402
from drivers.devices import DeviceSet  # noqa: E402
from drivers.events import GyroYaw, HeadAngles, TagRead, WheelTicks  # noqa: E402
from drivers.sim.emulators.bno055 import BNO055Emulator  # noqa: E402
from drivers.sim.emulators.head import HeadEmulator  # noqa: E402
from drivers.sim.emulators.pn532 import PN532Emulator, ntag213_memory  # noqa: E402
from drivers.sim.emulators.roboclaw import RoboClawEmulator  # noqa: E402


def rate(fn, n: int) -> float:
    t0 = time.perf_counter()
    fn()
    return n / (time.perf_counter() - t0)


def feed_chunks(codec, stream: bytes, chunk: int = 4096) -> int:
    count = 0
    for i in range(0, len(stream), chunk):
        count += len(codec.feed(stream[i:i + chunk]))
    return count


# -- codecs ----------------------------------------------------------------------------------
def bench_codecs(n: int) -> list[tuple[str, float, str, float | None]]:
    rows = []
    # PN532: InDataExchange READ replies (16 bytes of tag memory), as the reader receives them.
    reply = pn.ACK_FRAME + pn.build_frame(0x41, b"\x00" + tag_format.encode_record(1, 1.0, 2.0), tfi=pn.PN532_TO_HOST)
    stream = reply * n
    ours = rate(lambda: feed_chunks(pn.PN532Codec(), stream), n)

    from adafruit_pn532.adafruit_pn532 import PN532

    frame = pn.build_frame(0x41, b"\x00" + tag_format.encode_record(1, 1.0, 2.0), tfi=pn.PN532_TO_HOST)
    peer = PN532.__new__(PN532)  # skip __init__: no hardware to reset
    peer.debug = False
    peer._read_data = lambda count: frame

    def adafruit():
        for _ in range(n):
            peer._read_frame(17 + 2)

    rows.append(("PN532 READ reply (ACK+frame)", ours, "adafruit _read_frame (frame only)", rate(adafruit, n)))

    # RoboClaw: encoder replies; the codec is armed per request as the driver does.
    data = struct.pack(">IB", 123456, 0)
    wire = rc.encode_reply(0x80, 16, data)
    codec = rc.RoboClawCodec(0x80)

    def roboclaw():
        for _ in range(n):
            codec.request_read(16)
            codec.feed(wire)

    from basicmicro import Basicmicro

    claw = Basicmicro("/dev/null", 38400)

    def basicmicro_crc():
        for _ in range(n):
            claw.crc_clear()
            for b in b"\x80\x10" + data:
                claw.crc_update(b)

    rows.append(("RoboClaw encoder reply", rate(roboclaw, n), "basicmicro CRC only", rate(basicmicro_crc, n)))

    stream = (bytes([bn.READ_REPLY, 2, 0x10, 0x05]) + bytes([bn.STATUS_REPLY, bn.BUS_OVER_RUN])) * (n // 2)
    c = bn.BNO055Codec()
    c.expect(2)
    rows.append(("BNO055 replies", rate(lambda: feed_chunks(c, stream), n), "-", None))

    stream = dx.encode_status(1, 0, struct.pack("<i", 2100)) * n
    rows.append(("Dynamixel status packet", rate(lambda: feed_chunks(dx.DynamixelCodec(), stream), n), "-", None))
    return rows


# -- latency ---------------------------------------------------------------------------------
class Stamps:
    """Perf-counter stamps of the moment the world value was served by the emulator."""

    def __init__(self):
        self.version = 0
        self.served: dict[int, float] = {}

    def serve(self) -> int:
        v = self.version
        self.served.setdefault(v, time.perf_counter())
        return v


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def driver_latency(kind: str, samples: int) -> list[float]:
    """Bytes served by the emulator carrying a new value → the driver's event with it."""
    stamps = Stamps()
    latencies: list[float] = []
    got = threading.Event()
    if kind == "roboclaw":
        emu = RoboClawEmulator(lambda: (stamps.serve() * 10, stamps.version * 10)).start()
        config = {"wheels": {"url": emu.port, "rate_hz": 200}}
        match = lambda e, v: isinstance(e, WheelTicks) and e.left_ticks == v * 10 and e.right_ticks == v * 10
    elif kind == "bno055":
        emu = BNO055Emulator(lambda: (stamps.serve() % 300) * 1.0).start()
        config = {"gyro": {"url": emu.port, "rate_hz": 200}}
        match = lambda e, v: isinstance(e, GyroYaw) and abs(e.yaw + ((v % 300) * 3.141592653589793 / 180)
                                                            - (0 if (v % 300) <= 180 else 2 * 3.141592653589793)) < 1e-3
    elif kind == "pn532":
        def tag():
            v = stamps.serve()
            return ntag213_memory(bytes([4, 1, 2, 3, 4, 5, 6]), tag_format.encode_record(1, (v % 30) * 0.1, 1.0))
        emu = PN532Emulator(tag).start()
        config = {"rfid": {"middle": emu.port, "map_id": 1, "rate_hz": 200}}
        match = lambda e, v: isinstance(e, TagRead) and abs(e.x - (v % 30) * 0.1) < 1e-6
    else:
        emu = HeadEmulator(angles_override=lambda: (((stamps.serve() % 20) - 10) * 0.05, 0.0)).start()
        config = {"head": {"url": emu.port, "rate_hz": 200}}
        match = lambda e, v: isinstance(e, HeadAngles) and abs(e.pan - ((v % 20) - 10) * 0.05) < 2e-3
    devices = DeviceSet.from_config(config)
    devices.start()
    try:
        deadline = time.monotonic() + 10
        while len(latencies) < samples and time.monotonic() < deadline:
            stamps.version += 1
            v = stamps.version
            stamps.served.pop(v, None)
            while time.monotonic() < deadline:
                e = devices.get(timeout=0.2)
                if e is not None and match(e, v):
                    now = time.perf_counter()
                    if v in stamps.served:
                        latencies.append(now - stamps.served[v])
                    break
            time.sleep(0.003)
    finally:
        devices.close()
        emu.close()
    return latencies


def pyserial_echo_latency(samples: int) -> list[float]:
    """The floor: 8 bytes written on a pty master → returned by pyserial's read on the slave."""
    master, slave = os.openpty()
    import tty

    tty.setraw(slave)
    port = serial.serial_for_url(os.ttyname(slave), baudrate=115200, timeout=0.5)
    out = []
    try:
        for _ in range(samples):
            t0 = time.perf_counter()
            os.write(master, b"\x00\x00\xff\x00\xff\x00ab")
            port.read(8)
            out.append(time.perf_counter() - t0)
    finally:
        port.close()
        os.close(master)
        os.close(slave)
    return out


def pose_latency(samples: int) -> list[float] | str:
    """Wheel bytes served → first published pose that moved, through ENGINE's RobotPipeline."""
    try:
        from backend.pipeline import RobotPipeline
        from drivers.sim.demo import demo_map, demo_robot
    except ImportError as exc:
        return f"ENGINE pipeline not available ({exc})"
    stamps = Stamps()
    ticks = {"v": 0}
    emu_w = RoboClawEmulator(lambda: (stamps.serve() * 0 + ticks["v"], ticks["v"])).start()
    emu_g = BNO055Emulator(lambda: 0.0).start()
    devices = DeviceSet.from_config({"wheels": {"url": emu_w.port, "rate_hz": 100},
                                     "gyro": {"url": emu_g.port, "rate_hz": 100}})
    poses: list[tuple[float, float]] = []
    lock = threading.Lock()

    def publish(p):
        with lock:
            poses.append((time.perf_counter(), p["x"]))

    pipe = RobotPipeline("bench", demo_robot("bench"), demo_map(), None, devices, publish)
    latencies = []
    pipe.start()
    try:
        time.sleep(0.5)
        pipe.set_pose(5.0, 4.0, 0.0)
        time.sleep(0.3)
        for _ in range(samples):
            with lock:
                x0 = poses[-1][1] if poses else 5.0
            stamps.version += 1
            v = stamps.version
            ticks["v"] += 400  # ~3 cm forward for both wheels
            deadline = time.monotonic() + 2.0
            moved = None
            while time.monotonic() < deadline and moved is None:
                time.sleep(0.001)
                with lock:
                    for t, x in poses:
                        if v in stamps.served and t > stamps.served[v] and x > x0 + 0.01:
                            moved = t
                            break
            if moved is not None:
                latencies.append(moved - stamps.served[v])
            time.sleep(0.05)
    finally:
        pipe.close()
        emu_w.close()
        emu_g.close()
    return latencies


def reader_rates(seconds: float = 2.0) -> dict[str, float]:
    """Three PN532 readers polled concurrently, a tag under each: reads per second per reader."""
    memory = ntag213_memory(bytes([4, 9, 2, 3, 4, 5, 6]), tag_format.encode_record(1, 1.0, 1.0))
    emus = {r: PN532Emulator(lambda: memory).start() for r in ("left", "middle", "right")}
    devices = DeviceSet.from_config({"rfid": {**{r: e.port for r, e in emus.items()}, "map_id": 1}})
    devices.start()
    counts = {r: 0 for r in emus}
    try:
        time.sleep(0.5)  # initialization
        while devices.get(timeout=0) is not None:
            pass
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            e = devices.get(timeout=0.05)
            if isinstance(e, TagRead):
                counts[e.reader] += 1
    finally:
        devices.close()
        for e in emus.values():
            e.close()
    return {r: n / seconds for r, n in counts.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--samples", type=int, default=100)
    args = ap.parse_args()

    print(f"Frames decoded per second ({args.frames} frames each)")
    print(f"{'codec':32s} {'frames/s':>12s}   {'peer':34s} {'frames/s':>12s} {'ours/peer':>9s}")
    for name, ours, peer_name, peer in bench_codecs(args.frames):
        ratio = f"{ours / peer:9.2f}" if peer else f"{'-':>9s}"
        print(f"{name:32s} {ours:12,.0f}   {peer_name:34s} {peer or 0:12,.0f} {ratio}" if peer else
              f"{name:32s} {ours:12,.0f}   {peer_name:34s} {'-':>12s} {ratio}")

    print(f"\nLatency, emulator bytes → driver event over a pty ({args.samples} samples, ms)")
    floor = pyserial_echo_latency(args.samples)
    f50 = statistics.median(floor) * 1e3
    print(f"{'path':32s} {'p50':>8s} {'p99':>8s} {'n':>5s} {'p50/peer':>9s}")
    print(f"{'peer: pyserial echo over pty':32s} {f50:8.3f} {percentile(floor, 0.99) * 1e3:8.3f} {len(floor):5d} {1.0:9.2f}")
    event_p50 = None
    for kind in ("roboclaw", "bno055", "pn532", "head"):
        lat = driver_latency(kind, args.samples)
        if not lat:
            print(f"{kind:32s} no samples")
            continue
        p50 = statistics.median(lat) * 1e3
        if kind == "roboclaw":
            event_p50 = p50
        print(f"{kind + ' → event':32s} {p50:8.3f} {percentile(lat, 0.99) * 1e3:8.3f} {len(lat):5d} {p50 / f50:9.2f}")

    rates = reader_rates()
    print("\nThree PN532 readers polled concurrently (configured 25 Hz; issue asks >= 20 Hz each)")
    print("  " + "  ".join(f"{r}: {hz:.1f} reads/s" for r, hz in rates.items()))

    print("\nLatency, wheel bytes → published pose (ENGINE RobotPipeline, publishes every 16 ms)")
    lat = pose_latency(max(20, args.samples // 3))
    if isinstance(lat, str) or not lat:
        print(f"  not measured: {lat or 'no samples'}")
    else:
        p50 = statistics.median(lat) * 1e3
        ratio = f"{p50 / event_p50:.2f}x the roboclaw→event p50" if event_p50 else ""
        print(f"{'roboclaw → pose':32s} {p50:8.3f} {percentile(lat, 0.99) * 1e3:8.3f} {len(lat):5d}   {ratio}")


if __name__ == "__main__":
    main()
