"""The thin I/O half of every serial driver: open by URL, poll, recover by itself.

A `PolledSerialDevice` owns one thread. It opens its port with `serial.serial_for_url` (a
device path, a pty slave, `socket://host:port`, ...), runs the subclass's `initialize`, then
calls `poll` at `rate_hz`. Protocol trouble (`ProtocolError`: timeout, bad checksum, error
reply) is counted and reported as a `DeviceFault`; after `reinit_after` consecutive ones the
device is re-initialized, after `reopen_after` the port is closed and reopened. An OS-level
error (unplugged adapter) closes the port and retries opening it with back-off, so a device
that comes back (udev recreates the same symlink) is picked up without anyone's help.
"""
from __future__ import annotations

import logging
import termios
import threading
import time
from typing import Callable

import serial

from drivers.events import DeviceFault

log = logging.getLogger(__name__)

# What a vanished device raises from pyserial calls: termios.error is no OSError subclass,
# and read() raises TypeError when its fd is pulled away mid-call.
READ_TIMEOUT_S = 0.01
LINK_ERRORS = (serial.SerialException, OSError, termios.error, TypeError)


class ProtocolError(Exception):
    """A reply was missing, malformed or an error; the link itself may still be fine."""

    def __init__(self, message: str, counter: str = "protocol_errors"):
        super().__init__(message)
        self.counter = counter


class DeviceTimeout(ProtocolError):
    def __init__(self, message: str, counter: str = "timeouts"):
        super().__init__(message, counter)


class PolledSerialDevice:
    """Base of the serial drivers: thread, reconnect, counters, health()."""

    device = "serial"
    baudrate = 115200

    def __init__(self, url: str, emit: Callable[[object], None], *, name: str | None = None,
                 rate_hz: float = 50.0, clock: Callable[[], float] = time.time,
                 reinit_after: int = 3, reopen_after: int = 10, fault_interval: float = 0.2):
        self.url = url
        self.emit = emit
        self.name = name or self.device
        self.rate_hz = rate_hz
        self.clock = clock
        self.reinit_after = reinit_after
        self.reopen_after = reopen_after
        self.fault_interval = fault_interval
        self.stale_after = 1.0  # s without a good frame before health() says "not responding"
        self.port: serial.SerialBase | None = None
        self.counters: dict[str, int] = {"frames": 0, "errors": 0, "reconnects": 0, "reinits": 0}
        self.last_seen: float | None = None
        self.last_error: str | None = None
        self._consecutive = 0
        self._last_fault = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.RLock()  # serializes port use (poll thread vs. commands)
        self._initialized = False

    # -- subclass hooks -------------------------------------------------------------------
    def initialize(self, port: serial.SerialBase) -> None:
        """Bring the device into its working mode after (re)connecting."""

    def poll(self, port: serial.SerialBase) -> None:
        """One polling cycle: exchange frames, emit events, raise ProtocolError on trouble."""
        raise NotImplementedError

    # -- bookkeeping used by subclasses -----------------------------------------------------
    def count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    def seen(self) -> float:
        """A good frame arrived: count it and return its timestamp."""
        t = self.clock()
        self.counters["frames"] += 1
        self.last_seen = t
        self._consecutive = 0
        return t

    def fault(self, message: str, force: bool = False) -> None:
        self.last_error = message
        now = time.monotonic()
        if force or now - self._last_fault >= self.fault_interval:
            self._last_fault = now
            self.emit(DeviceFault(self.clock(), self.name, message))
        log.debug("%s: %s", self.name, message)

    # -- lifecycle ---------------------------------------------------------------------------
    def open_port(self) -> serial.SerialBase:
        # A fixed short read timeout: reads return at the first byte, and callers loop to
        # their own deadline (setting pyserial's timeout per read re-runs tcsetattr each time).
        port = serial.serial_for_url(self.url, baudrate=self.baudrate, bytesize=8, parity="N",
                                     stopbits=1, timeout=READ_TIMEOUT_S, write_timeout=0.5)
        port.reset_input_buffer()
        return port

    def connect(self) -> None:
        """Open (if needed) and initialize; raises on failure."""
        with self._lock:
            if self.port is None:
                self.port = self.open_port()
            self.initialize(self.port)
            self._initialized = True

    def disconnect(self) -> None:
        with self._lock:
            if self.port is not None:
                try:
                    self.port.close()
                except Exception:  # closing a vanished device may fail; it is gone either way
                    pass
            self.port = None
            self._initialized = False

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"driver-{self.name}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.disconnect()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    def _run(self) -> None:
        backoff = 0.02
        period = 1.0 / self.rate_hz
        next_poll = time.monotonic()
        while not self._stop.is_set():
            if not self._initialized:
                try:
                    self.connect()
                    backoff = 0.02
                except LINK_ERRORS as exc:
                    self.disconnect()
                    self.fault(f"cannot open {self.url}: {exc}")
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, 0.5)
                    continue
                except ProtocolError as exc:
                    self.count("errors")
                    self.count(exc.counter)
                    self.fault(f"initialization failed: {exc}")
                    self._consecutive += 1
                    if self._consecutive >= self.reopen_after:
                        self.disconnect()
                        self._consecutive = 0
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, 0.5)
                    continue
            try:
                with self._lock:
                    if self.port is None:
                        continue
                    self.poll(self.port)
            except ProtocolError as exc:
                self.count("errors")
                self.count(exc.counter)
                self._consecutive += 1
                self.fault(str(exc))
                if self._consecutive >= self.reopen_after:
                    self.count("reconnects")
                    self.disconnect()
                    self._consecutive = 0
                elif self._consecutive % self.reinit_after == 0:
                    self.count("reinits")
                    self._initialized = False
            except LINK_ERRORS as exc:
                self.count("errors")
                self.count("disconnects")
                self.fault(f"link lost: {exc}", force=True)
                self.count("reconnects")
                self.disconnect()
                continue
            next_poll += period
            delay = next_poll - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_poll = time.monotonic()  # fell behind: do not burst to catch up

    def health(self) -> dict:
        return {
            "device": self.device,
            "url": self.url,
            "connected": self.port is not None and self._initialized,
            # Port open but no good frame for a second: silent device or broken cable.
            "responding": self.last_seen is not None and self.clock() - self.last_seen < self.stale_after,
            "frames": self.counters["frames"],
            "errors": self.counters["errors"],
            "last_seen": self.last_seen,
            "last_error": self.last_error,
            "counters": dict(self.counters),
        }
