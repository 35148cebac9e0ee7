"""Every driver against its emulator over a real pty, and every fault of issue 4 item 4 against
every driver: the driver reports it and recovers by itself, with correct values afterwards."""
from __future__ import annotations

import math
import time

import pytest

from drivers import tag_format
from drivers.bno055 import BNO055Gyro
from drivers.dynamixel import DynamixelHead
from drivers.events import DeviceFault, GyroYaw, HeadAngles, TagRead, TagRejected, WheelTicks
from drivers.pn532 import PN532Reader
from drivers.roboclaw import RoboClawWheels
from drivers.sim.emulators.bno055 import BNO055Emulator
from drivers.sim.emulators.head import HeadEmulator
from drivers.sim.emulators.pn532 import PN532Emulator, ntag213_memory
from drivers.sim.emulators.roboclaw import RoboClawEmulator

UID = bytes.fromhex("04A1B2C3D4E5F6")
MAP_ID = 903
BOUNDS = (0.0, 0.0, 12.0, 9.0)


class World:
    """What the emulators sense; tests move it and check what the drivers report."""

    def __init__(self):
        self.ticks = [1000, 2000]
        self.heading_cw = 30.0
        self.tag = ntag213_memory(UID, tag_format.encode_record(MAP_ID, 4.25, 3.5))


def rig_pn532(world, emit, **driver_options):
    emu = PN532Emulator(lambda: world.tag).start()
    drv = PN532Reader(emu.port, emit, reader="left", map_id=MAP_ID, map_bounds=BOUNDS, rate_hz=40, **driver_options)
    good = lambda e: isinstance(e, TagRead) and (e.uid, e.x, e.y) == (UID.hex().upper(), 4.25, 3.5)
    return emu, drv, good


def rig_roboclaw(world, emit):
    emu = RoboClawEmulator(lambda: tuple(world.ticks)).start()
    drv = RoboClawWheels(emu.port, emit, rate_hz=50)
    return emu, drv, lambda e: isinstance(e, WheelTicks) and (e.left_ticks, e.right_ticks) == tuple(world.ticks)


def rig_bno055(world, emit):
    emu = BNO055Emulator(lambda: world.heading_cw).start()
    drv = BNO055Gyro(emu.port, emit, rate_hz=50)
    def good(e):
        if not isinstance(e, GyroYaw):
            return False
        error = e.yaw + math.radians(world.heading_cw)  # yaw is CCW: -heading, wrapped
        return abs(math.atan2(math.sin(error), math.cos(error))) < 1e-9 and -math.pi < e.yaw <= math.pi
    return emu, drv, good


def rig_head(world, emit):
    emu = HeadEmulator(speed=50.0).start()
    drv = DynamixelHead(emu.port, emit, rate_hz=40)
    drv.command(0.4, 0.25)
    return emu, drv, lambda e: (isinstance(e, HeadAngles) and e.pan == pytest.approx(0.4, abs=2e-3)
                                and e.tilt == pytest.approx(0.25, abs=2e-3))


RIGS = {"pn532": rig_pn532, "roboclaw": rig_roboclaw, "bno055": rig_bno055, "head": rig_head}


@pytest.fixture(params=sorted(RIGS))
def rig(request, collector):
    world = World()
    emu, drv, good = RIGS[request.param](world, collector)
    drv.start()
    yield request.param, world, emu, drv, good, collector
    drv.close()
    emu.close()


def test_driver_reads_its_emulator(rig):
    name, world, emu, drv, good, events = rig
    events.wait_for(good)
    # Change the world: the next events follow it.
    world.ticks = [world.ticks[0] + 321, world.ticks[1] - 50]
    world.heading_cw = 300.0
    events.wait_for(good)
    h = drv.health()
    assert h["connected"] and h["responding"] and h["frames"] > 0 and h["last_seen"] is not None


def test_silent_device_shows_as_not_responding(rig, wait_until):
    name, world, emu, drv, good, events = rig
    events.wait_for(good)
    drv.stale_after = 0.3
    emu.inject("silence", duration=0.8)
    assert wait_until(lambda: not drv.health()["responding"], timeout=3.0)
    events.drain()
    events.wait_for(good, timeout=5.0)
    assert drv.health()["responding"]


@pytest.mark.parametrize("fault", ["garbage", "truncate", "bad_checksum", "silence"])
def test_fault_is_survived(rig, fault, wait_until):
    name, world, emu, drv, good, events = rig
    events.wait_for(good)
    errors_before = drv.health()["errors"]
    if fault == "silence":
        emu.inject("silence", duration=0.3)
    else:
        emu.inject(fault, count=3)
    if fault != "garbage":  # garbage before a frame is skipped by design; the rest must be noticed
        assert wait_until(lambda: drv.health()["errors"] > errors_before)
        events.wait_for(lambda e: isinstance(e, DeviceFault) and e.device == drv.name)
        if name == "roboclaw":  # counted under what happened
            counter = {"truncate": "dropped_packets", "silence": "dropped_packets", "bad_checksum": "crc_errors"}
            assert drv.health()["counters"].get(counter[fault], 0) > 0
    events.drain()
    events.wait_for(good, timeout=4.0)  # recovered by itself, values right again
    assert drv.health()["connected"]


def test_unplug_and_replug(rig, wait_until):
    name, world, emu, drv, good, events = rig
    events.wait_for(good)
    emu.inject("unplug")
    assert wait_until(lambda: not drv.health()["connected"], timeout=3.0)
    events.wait_for(lambda e: isinstance(e, DeviceFault) and e.device == drv.name)
    time.sleep(0.2)
    emu.inject("replug")
    events.drain()
    events.wait_for(good, timeout=5.0)
    h = drv.health()
    assert h["connected"] and h["counters"].get("reconnects", 0) >= 1


def test_pn532_reports_a_foreign_tag_without_using_it(collector):
    world = World()
    world.tag = ntag213_memory(UID, tag_format.encode_record(MAP_ID + 1, 4.25, 3.5))
    emu, drv, _ = rig_pn532(world, collector)
    with emu, drv:
        rejected = collector.wait_for(lambda e: isinstance(e, TagRejected))
        assert rejected.reason == "wrong_map" and rejected.reader == "left"
        world.tag = ntag213_memory(UID, tag_format.encode_record(MAP_ID, 20.0, 3.5))
        collector.wait_for(lambda e: isinstance(e, TagRejected) and e.reason == "out_of_bounds")
        world.tag = None  # tag leaves the field: polls continue, nothing is read
        polls = lambda: drv.health()["counters"]["polls"]
        p0 = polls()
        deadline = time.monotonic() + 5
        while polls() < p0 + 2:  # a poll in flight when the tag left may still report it
            assert time.monotonic() < deadline, "the reader stopped polling"
            time.sleep(0.01)
        collector.drain()
        p1 = polls()
        while polls() < p1 + 8:  # eight whole polls with the field empty
            assert time.monotonic() < deadline + 5, "the reader stopped polling"
            time.sleep(0.01)
        assert not [e for e in collector.drain() if isinstance(e, (TagRead, TagRejected))]
    assert not any(isinstance(e, TagRead) for e in collector.seen)


def test_pn532_tag_leaving_mid_read_is_not_a_link_fault(collector, wait_until):
    """A tag that answers InListPassiveTarget but is gone for the READ: counted, no re-init."""
    world = World()

    def flickering():  # present while listing, gone by the READ
        return world.tag if emu.commands and emu.commands[-1] == 0x4A else None

    emu = PN532Emulator(flickering).start()
    # Timeouts far above the emulator's reply time: a loaded machine's scheduling delay must not
    # count as the link fault this test says the flicker is not.
    drv = PN532Reader(emu.port, collector, reader="middle", rate_hz=40, ack_timeout=1.0, reply_timeout=1.0)
    with emu, drv:
        assert wait_until(lambda: drv.health()["counters"].get("tag_errors", 0) >= 5)
        h = drv.health()
    assert h["counters"]["reinits"] == 0 and h["errors"] == 0
    assert not any(isinstance(e, DeviceFault) for e in collector.drain())


def test_pn532_recovers_one_corrupted_reply_with_a_nack(collector, wait_until):
    world = World()
    emu, drv, good = rig_pn532(world, collector, ack_timeout=1.0, reply_timeout=1.0)  # only the NACK may fail a read
    with emu, drv:
        collector.wait_for(good)
        emu.inject("bad_checksum", count=1)
        assert wait_until(lambda: drv.health()["counters"].get("nacks", 0) == 1)
        collector.drain()
        collector.wait_for(good)
        h = drv.health()
    assert h["errors"] == 0  # the NACK fetched a good copy: nothing was lost
    assert p_nack_seen(emu)


def p_nack_seen(emu) -> bool:
    return emu.nacks_received >= 1


def test_pn532_noise_ending_in_a_start_code_before_the_ack_is_read_through(tag_memory):
    """Noise then 00 FF just ahead of the ACK: the codec reports a checksum error and resyncs on the
    ACK and the reply behind it; the command succeeds, the error is counted."""
    import serial

    from drivers.pn532 import PN532Client
    from drivers.sim.emulators.pn532 import FIRMWARE

    emu = PN532Emulator(lambda: tag_memory, seed=5).start()
    port = serial.serial_for_url(emu.port, baudrate=115200, timeout=0.01)
    counts = {}
    try:
        client = PN532Client(port, ack_timeout=0.5, reply_timeout=0.5,
                             count=lambda key, n=1: counts.__setitem__(key, counts.get(key, 0) + n))
        client.setup()
        for _ in range(3):
            emu.inject("ack_noise")
            assert client.firmware_version() == tuple(FIRMWARE)
        assert client.list_target().uid == UID
    finally:
        port.close()
        emu.close()
    assert counts.get("checksum_errors", 0) == 3


def test_pn532_without_max_retries_never_answers_a_poll(tag_memory):
    """Why the driver sets RFConfiguration MaxRetries: the power-on chip waits for a tag forever."""
    import serial

    from drivers import pn532 as p
    from drivers.transport import DeviceTimeout

    present = {"tag": None}
    with PN532Emulator(lambda: present["tag"]) as emu:
        port = serial.serial_for_url(emu.port, baudrate=115200, timeout=0.05)
        client = p.PN532Client(port, reply_timeout=0.2)
        client.wake()
        client.call(p.sam_configuration(), p.CMD_SAM_CONFIGURATION)
        with pytest.raises(DeviceTimeout):
            client.list_target()
        client.setup()  # bounded retries: "no tag" is an answer now
        assert client.list_target() is None
        present["tag"] = tag_memory
        assert client.list_target().uid == UID
        port.close()


def test_roboclaw_controller_reset_keeps_cumulative_counts(collector):
    world = World()
    emu, drv, good = rig_roboclaw(world, collector)
    with emu, drv:
        collector.wait_for(good)
        for _ in range(10):
            world.ticks = [world.ticks[0] + 40, world.ticks[1] + 40]
            time.sleep(0.02)
        collector.wait_for(good)
        before = list(world.ticks)
        emu.inject("reset")  # power cycle: counters restart at zero
        world.ticks = [world.ticks[0] + 25, world.ticks[1] + 25]
        fault = collector.wait_for(lambda e: isinstance(e, DeviceFault) and "reset" in e.message)
        assert "cumulative" in fault.message
        collector.wait_for(good)  # cumulative counts continue as if nothing happened
        assert drv.health()["counters"]["resets"] >= 2 and world.ticks[0] == before[0] + 25


@pytest.mark.parametrize("baud", [2400, 9600])
def test_roboclaw_at_a_slow_baud_rate_initializes(collector, baud):
    """The version reply takes 0.12 s on the wire at 2400 baud: the reply timeout allows for it."""
    emu = RoboClawEmulator(lambda: (1000, 2000), wire_baud=baud).start()
    drv = RoboClawWheels(emu.port, collector, baudrate=baud, rate_hz=10)
    with emu, drv:
        collector.wait_for(lambda e: isinstance(e, WheelTicks) and (e.left_ticks, e.right_ticks) == (1000, 2000),
                           timeout=5.0)
        assert drv.health()["firmware"]


def test_roboclaw_wraparound_is_seamless(collector):
    world = World()
    world.ticks = [2**32 - 100, 50]
    emu = RoboClawEmulator(lambda: (world.ticks[0] & 0xFFFFFFFF, world.ticks[1])).start()
    drv = RoboClawWheels(emu.port, collector, rate_hz=50)
    with emu, drv:
        collector.wait_for(lambda e: isinstance(e, WheelTicks) and e.left_ticks == -100)
        for _ in range(5):
            world.ticks[0] += 60
            time.sleep(0.03)
        collector.wait_for(lambda e: isinstance(e, WheelTicks) and e.left_ticks == 200)
        assert drv.health()["counters"].get("wraps", 0) == 1


def test_bno055_bus_over_runs_are_retried(collector):
    emu = BNO055Emulator(lambda: 90.0, overrun_rate=0.4, seed=3).start()
    drv = BNO055Gyro(emu.port, collector, rate_hz=50, retries=8)
    with emu, drv:
        for _ in range(10):
            collector.wait_for(lambda e: isinstance(e, GyroYaw) and e.yaw == pytest.approx(-math.pi / 2))
        assert drv.health()["counters"]["over_runs"] > 0


def test_bno055_chip_reset_is_detected_and_the_heading_resumes(collector):
    world = {"cw": 40.0}
    emu = BNO055Emulator(lambda: world["cw"]).start()
    drv = BNO055Gyro(emu.port, collector, rate_hz=50, mode_check_s=0.1)
    with emu, drv:
        collector.wait_for(lambda e: isinstance(e, GyroYaw) and e.yaw == pytest.approx(-math.radians(40.0)))
        emu.inject("reset")  # back in CONFIG mode, heading re-zeroed at 40 deg
        fault = collector.wait_for(lambda e: isinstance(e, DeviceFault) and "reset" in e.message)
        assert "heading zero changed" in fault.message
        # Nothing the CONFIG-mode chip said (heading 0) was published as a heading.
        assert not [e for e in collector.seen if isinstance(e, GyroYaw) and e.yaw == 0.0]
        world["cw"] = 70.0
        collector.wait_for(lambda e: isinstance(e, GyroYaw) and e.yaw == pytest.approx(-math.radians(30.0)))
        assert drv.health()["counters"]["resets"] == 1


def _bno055_replug(collector, wait_until, reset_while_unplugged: bool):
    world = {"cw": 40.0}
    emu = BNO055Emulator(lambda: world["cw"]).start()
    drv = BNO055Gyro(emu.port, collector, rate_hz=50)
    with emu, drv:
        collector.wait_for(lambda e: isinstance(e, GyroYaw) and e.yaw == pytest.approx(-math.radians(40.0)))
        emu.inject("unplug")  # the USB adapter out: the chip it powers goes down with it
        assert wait_until(lambda: not drv.health()["connected"], timeout=3.0)
        if reset_while_unplugged:
            emu.inject("reset")  # fusion restarts at power-up: the new zero is the heading of now
        emu.inject("replug")
        world["cw"] = 55.0
        collector.drain()
        first = collector.wait_for(lambda e: isinstance(e, GyroYaw), timeout=5.0)
        return first, [e for e in collector.seen if isinstance(e, DeviceFault)], drv.health()


def test_bno055_that_lost_power_while_unplugged_announces_the_new_zero(collector, wait_until):
    first, faults, health = _bno055_replug(collector, wait_until, reset_while_unplugged=True)
    assert first.yaw == pytest.approx(-math.radians(15.0))  # 55 - 40: the zero moved
    zero = [f for f in faults if "heading zero changed" in f.message]
    assert zero and zero[0].t <= first.t, [f.message for f in faults]
    assert health["counters"]["resets"] == 1


def test_bno055_that_kept_power_while_unplugged_keeps_its_zero(collector, wait_until):
    first, faults, health = _bno055_replug(collector, wait_until, reset_while_unplugged=False)
    assert first.yaw == pytest.approx(-math.radians(55.0))
    assert not [f for f in faults if "heading zero changed" in f.message]
    assert health["counters"].get("resets", 0) == 0


def test_head_follows_commands(collector):
    goals = []
    emu = HeadEmulator(speed=20.0, on_goal=lambda pan, tilt: goals.append((pan, tilt))).start()
    drv = DynamixelHead(emu.port, collector, rate_hz=40)
    with emu, drv:
        for pan, tilt in [(0.5, 0.1), (-1.0, 0.3)]:
            drv.command(pan, tilt)
            collector.wait_for(lambda e: isinstance(e, HeadAngles) and abs(e.pan - pan) < 2e-3
                               and abs(e.tilt - tilt) < 2e-3)
            assert emu.angles() == pytest.approx((pan, tilt), abs=2e-3)
            assert emu.goals() == pytest.approx((pan, tilt), abs=2e-3) == goals[-1]
        with pytest.raises(ValueError):
            drv.command(math.nan, 0.0)


def test_driver_over_a_network_serial_bridge(collector):
    """`socket://host:port` (a ser2net-style bridge) works like a local port."""
    import os
    import select
    import socket
    import threading

    emu = BNO055Emulator(lambda: 135.0).start()
    server = socket.create_server(("127.0.0.1", 0))
    port_number = server.getsockname()[1]
    stop = threading.Event()

    def bridge():
        conn, _ = server.accept()
        fd = os.open(emu.port, os.O_RDWR | os.O_NOCTTY)
        try:
            while not stop.is_set():
                ready, _, _ = select.select([conn, fd], [], [], 0.05)
                if conn in ready:
                    data = conn.recv(4096)
                    if not data:
                        break
                    os.write(fd, data)
                if fd in ready:
                    conn.sendall(os.read(fd, 4096))
        finally:
            os.close(fd)
            conn.close()

    thread = threading.Thread(target=bridge, daemon=True)
    thread.start()
    drv = BNO055Gyro(f"socket://127.0.0.1:{port_number}", collector, rate_hz=50)
    try:
        with drv:
            collector.wait_for(lambda e: isinstance(e, GyroYaw) and e.yaw == pytest.approx(-math.radians(135.0)))
    finally:
        stop.set()
        thread.join(timeout=2)
        server.close()
        emu.close()


REJECTED_UNDER = {"roboclaw": "crc_errors"}  # packet serial: only the CRC tells replies apart


def test_reply_to_another_request_is_rejected_and_counted(rig, wait_until):
    """A well-formed frame answering another command (or from another servo / address) is
    never taken for the reply: it is counted and the values published stay right."""
    name, world, emu, drv, good, events = rig
    events.wait_for(good)
    events.drain()
    since = len(events.seen)
    counter = REJECTED_UNDER.get(name, "mismatched_replies")
    emu.inject("foreign_reply", count=3)
    assert wait_until(lambda: drv.health()["counters"].get(counter, 0) >= 1)
    if counter == "mismatched_replies":  # the timeout that follows says what came instead
        fault = events.wait_for(lambda e: isinstance(e, DeviceFault) and e.device == drv.name)
        assert "not for this request" in fault.message, fault.message
    events.wait_for(good, timeout=4.0)
    readings = [e for e in events.seen[since:] + events.drain() if isinstance(e, (TagRead, WheelTicks, GyroYaw, HeadAngles))]
    assert readings and all(good(e) for e in readings), [e for e in readings if not good(e)][:3]


def test_device_vanishing_mid_frame_is_a_fault_not_a_crash(rig, wait_until):
    name, world, emu, drv, good, events = rig
    events.wait_for(good)
    emu.inject("vanish")  # half of the next reply, then the cable is gone
    fault = events.wait_for(lambda e: isinstance(e, DeviceFault) and e.device == drv.name
                            and ("link lost" in e.message or "cannot open" in e.message))
    assert wait_until(lambda: not drv.health()["connected"])
    assert drv._thread is not None and drv._thread.is_alive(), fault
    emu.inject("replug")
    events.drain()
    events.wait_for(good, timeout=5.0)
    h = drv.health()
    assert h["connected"] and h["counters"]["reconnects"] >= 1 and h["counters"].get("driver_errors", 0) == 0


def test_head_servo_overload_is_reported_and_the_command_resent_after_power_cycle(collector):
    emu = HeadEmulator(speed=50.0).start()
    drv = DynamixelHead(emu.port, collector, rate_hz=40)
    at = lambda pan, tilt: lambda e: (isinstance(e, HeadAngles) and abs(e.pan - pan) < 2e-3  # noqa: E731
                                      and abs(e.tilt - tilt) < 2e-3)
    with emu, drv:
        drv.command(0.4, 0.25)
        collector.wait_for(at(0.4, 0.25))
        emu.inject("overload")  # the tilt servo shuts its torque off
        drv.command(0.4, -0.1)
        fault = collector.wait_for(lambda e: isinstance(e, DeviceFault) and "hardware alert" in e.message)
        assert "servo 2" in fault.message and "overload" in fault.message
        # The angles published stay the truth: the tilt did not move.
        collector.drain()
        collector.wait_for(at(0.4, 0.25))
        assert drv.health()["counters"]["hardware_alerts"] >= 1
        emu.inject("replug")  # a power cycle clears the alert; nobody commands the head again
        collector.wait_for(at(0.4, -0.1), timeout=5.0)


def _silent_at_start(emu):
    emu.inject("silence", duration=30.0)  # powered, wired, but never answering
    return emu


MISCONFIGURED = {
    # RoboClaw at address 129, the driver asks 128: it ignores every request.
    "roboclaw": (lambda: RoboClawEmulator(address=0x81).start(),
                 lambda port, emit: RoboClawWheels(port, emit), "address 128"),
    # The tilt servo's ID is 2, configured as 3.
    "head": (lambda: HeadEmulator().start(), lambda port, emit: DynamixelHead(port, emit, tilt_id=3),
             "servo 3 did not answer; are the servos set to IDs 1 (pan) and 3 (tilt)"),
    "bno055": (lambda: _silent_at_start(BNO055Emulator().start()), lambda port, emit: BNO055Gyro(port, emit),
               "UART mode (PS1 high"),
    "pn532": (lambda: _silent_at_start(PN532Emulator().start()), lambda port, emit: PN532Reader(port, emit),
              "HSU (UART) mode"),
}


@pytest.mark.parametrize("name", sorted(MISCONFIGURED))
def test_a_device_that_never_answers_gets_a_hint_at_the_likely_setting(name, collector):
    make_emulator, make_driver, needle = MISCONFIGURED[name]
    emu = make_emulator()
    drv = make_driver(emu.port, collector)
    with emu, drv:
        fault = collector.wait_for(lambda e: isinstance(e, DeviceFault) and "initialization failed" in e.message)
        assert not drv.health()["connected"] and drv.health()["frames"] == 0
    assert needle in fault.message, fault.message


@pytest.mark.parametrize("name", ["bno055", "head", "pn532"])
def test_a_half_duplex_adapter_echoing_requests_is_read_through(name, collector):
    """The host's own frames coming back (one-wire TTL adapters) are not replies: dropped, uncounted."""
    world = World()
    if name == "head":
        emu = HeadEmulator(speed=50.0, echo=True).start()
        drv = DynamixelHead(emu.port, collector)
        drv.command(0.4, 0.25)
        good = lambda e: isinstance(e, HeadAngles) and abs(e.pan - 0.4) < 2e-3 and abs(e.tilt - 0.25) < 2e-3  # noqa: E731
    elif name == "pn532":
        emu = PN532Emulator(lambda: world.tag, echo=True).start()
        drv = PN532Reader(emu.port, collector, reader="left", map_id=MAP_ID, map_bounds=BOUNDS)
        good = lambda e: isinstance(e, TagRead) and (e.x, e.y) == (4.25, 3.5)  # noqa: E731
    else:
        emu = BNO055Emulator(lambda: world.heading_cw, echo=True).start()
        drv = BNO055Gyro(emu.port, collector)
        good = lambda e: isinstance(e, GyroYaw) and e.yaw == pytest.approx(-math.radians(30.0))  # noqa: E731
    with emu, drv:
        for _ in range(3):
            collector.wait_for(good)
        h = drv.health()
    assert h["errors"] == 0 and h["counters"].get("mismatched_replies", 0) == 0


def test_bno055_that_only_over_runs_gives_up_after_its_retries(collector):
    emu = BNO055Emulator(lambda: 90.0, overrun_rate=1.0).start()
    drv = BNO055Gyro(emu.port, collector, retries=3)
    with emu, drv:
        fault = collector.wait_for(lambda e: isinstance(e, DeviceFault) and "in a row" in e.message)
        h = drv.health()
    assert "BUS_OVER_RUN 4 times in a row" in fault.message
    assert h["counters"]["over_runs_exhausted"] >= 1 and h["counters"]["over_runs"] >= 4
    assert not any(isinstance(e, GyroYaw) for e in collector.seen)
