"""Users' mistakes when pointing a driver at a port: each gives an error naming the device,
the URL and the likely cause, and none of them kills a driver thread. Real ports only: pty
pairs from the emulators, a closed TCP port, a regular file, a pty the process may not open."""
from __future__ import annotations

import math
import os
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from backend.cli import main
from drivers.bno055 import BNO055Gyro
from drivers.devices import DeviceSet
from drivers.events import DeviceFault, GyroYaw
from drivers.sim.emulators.bno055 import BNO055Emulator
from drivers.sim.emulators.pn532 import PN532Emulator

REPO = Path(__file__).resolve().parents[2]


def _open_fault(url: str, collector, wait_until) -> str:
    """The driver's report about `url`, after checking its thread keeps trying."""
    drv = BNO055Gyro(url, collector, rate_hz=50)
    with drv:
        fault = collector.wait_for(lambda e: isinstance(e, DeviceFault))
        # Still retrying (the device may be plugged in later), and not through the bug path.
        assert wait_until(lambda: drv.health()["counters"].get("reconnects", 0) == 0 and drv._thread.is_alive())
        assert drv.health()["counters"].get("driver_errors", 0) == 0
        assert not drv.health()["connected"]
    assert fault.device == "gyro"
    return fault.message


def test_missing_device_path_says_so(tmp_path, collector, wait_until):
    url = str(tmp_path / "ttyUSB7")
    message = _open_fault(url, collector, wait_until)
    assert f"cannot open {url} for gyro (bno055)" in message and "is it plugged in" in message


def test_a_file_that_is_no_serial_port(tmp_path, collector, wait_until):
    path = tmp_path / "notes.txt"
    path.write_text("not a tty")
    message = _open_fault(str(path), collector, wait_until)
    assert str(path) in message and "not a serial port" in message
    assert path.read_text() == "not a tty"  # nothing was written into it


def test_nothing_listening_at_a_network_bridge(collector, wait_until):
    with socket.socket() as s:  # a port that was free a moment ago: nobody listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"socket://127.0.0.1:{port}"
    message = _open_fault(url, collector, wait_until)
    assert url in message and "nothing listens there" in message


@pytest.mark.parametrize("url,needle", [
    ("tcp://192.168.1.20:4001", "unknown URL scheme 'tcp'"),
    ("socket://192.168.1.20", "not of the form socket://HOST:PORT"),
    ("socket://:4001", "not of the form socket://HOST:PORT"),
    ("rfc2217://host:99999", "not of the form rfc2217://HOST:PORT"),
])
def test_malformed_url_is_refused_when_configured(url, needle, collector):
    # Before, an unknown scheme raised inside the driver thread and killed it silently.
    with pytest.raises(ValueError) as info:
        BNO055Gyro(url, collector)
    assert needle in str(info.value) and "gyro (bno055)" in str(info.value)
    with pytest.raises(ValueError) as info:
        DeviceSet.from_config({"wheels": {"url": url}})
    assert needle in str(info.value) and "wheels (roboclaw)" in str(info.value)


def test_a_port_in_use_is_refused_and_the_first_user_keeps_it(collector, wait_until):
    with BNO055Emulator(lambda: 90.0) as emu:
        first = BNO055Gyro(emu.port, collector, rate_hz=50)
        second_events = []
        second = BNO055Gyro(emu.port, second_events.append, rate_hz=50, name="gyro2")
        with first:
            collector.wait_for(lambda e: isinstance(e, GyroYaw))
            with second:
                assert wait_until(lambda: second.health()["last_error"] is not None)
            collector.drain()
            collector.wait_for(lambda e: isinstance(e, GyroYaw) and e.yaw == pytest.approx(-math.pi / 2))
            assert first.health()["errors"] == 0  # two readers never interleaved on the line
    message = second.health()["last_error"]
    assert f"cannot open {emu.port} for gyro2" in message and "in use by another program" in message
    assert not any(isinstance(e, GyroYaw) for e in second_events)


def test_tag_write_on_a_reader_the_service_is_polling(collector, wait_until, capsys):
    from drivers.pn532 import PN532Reader

    with PN532Emulator(lambda: None) as emu, PN532Reader(emu.port, collector, rate_hz=20) as reader:
        assert wait_until(lambda: reader.health()["counters"].get("polls", 0) > 2)
        code = main(["tag-write", "--port", emu.port, "--map-id", "1", "--x", "1", "--y", "1", "--wait", "0.2"])
        assert reader.health()["errors"] == 0
    err = capsys.readouterr().err
    assert code == 2 and f"cannot open the PN532 at {emu.port}" in err and "in use by another program" in err


def test_tag_write_with_a_malformed_url(capsys):
    assert main(["tag-write", "--port", "ftp://reader", "--map-id", "1", "--x", "1", "--y", "1"]) == 2
    assert "unknown URL scheme 'ftp'" in capsys.readouterr().err


def _unprivileged(argv: list[str]) -> list[str] | None:
    """`argv` run without the power to ignore file permissions (root keeps uid 0 but loses
    CAP_DAC_OVERRIDE through setpriv); None where that cannot be arranged."""
    if os.geteuid() != 0:
        return argv
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return None
    return [setpriv, "--bounding-set=-dac_override,-dac_read_search", *argv]


def test_permission_denied_names_the_fix():
    with BNO055Emulator(lambda: 0.0) as emu:
        os.chmod(os.path.realpath(emu.port), 0)  # what a tty outside the user's groups looks like
        script = textwrap.dedent(f"""
            import time
            from drivers.bno055 import BNO055Gyro
            drv = BNO055Gyro({emu.port!r}, lambda e: None)
            drv.start()
            deadline = time.monotonic() + 5
            while drv.health()["last_error"] is None and time.monotonic() < deadline:
                time.sleep(0.02)
            print(drv.health()["last_error"])
            print(drv._thread.is_alive())
            drv.close()
        """)
        argv = _unprivileged([sys.executable, "-c", script])
        if argv is None:
            pytest.skip("running as root without setpriv: permissions cannot be enforced")
        done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=30)
        if "Operation not permitted" in done.stderr and "setpriv" in done.stderr:
            pytest.skip("this container does not allow dropping capabilities")
    assert done.returncode == 0, done.stderr
    last_error, alive = done.stdout.strip().splitlines()[-2:]
    assert f"cannot open {emu.port} for gyro (bno055)" in last_error
    assert "permission denied" in last_error and "dialout" in last_error
    assert alive == "True"


class _GyroWithABug(BNO055Gyro):
    """A driver whose poll trips over something nobody foresaw, once."""

    tripped = False

    def poll(self, port):
        if not self.tripped and self.counters["frames"] > 3:
            self.tripped = True
            raise KeyError("a reply field nobody expected")
        super().poll(port)


def test_a_driver_bug_is_a_fault_and_the_thread_recovers(collector):
    with BNO055Emulator(lambda: 90.0) as emu, _GyroWithABug(emu.port, collector, rate_hz=50) as drv:
        fault = collector.wait_for(lambda e: isinstance(e, DeviceFault) and "driver error" in e.message)
        assert "KeyError" in fault.message and fault.device == "gyro"
        collector.drain()
        collector.wait_for(lambda e: isinstance(e, GyroYaw) and e.yaw == pytest.approx(-math.pi / 2))
        h = drv.health()
    assert h["connected"] and h["counters"]["driver_errors"] == 1 and drv.tripped
