"""The thin I/O half of every serial driver: open by URL, poll, recover by itself.

A `PolledSerialDevice` owns one thread. It opens its port with `serial.serial_for_url` (a
device path, a pty slave, `socket://host:port`, ...), runs the subclass's `initialize`, then
calls `poll` at `rate_hz`. Protocol trouble (`ProtocolError`: timeout, bad checksum, error
reply) is counted and reported as a `DeviceFault`; after `reinit_after` consecutive ones the
device is re-initialized, after `reopen_after` the port is closed and reopened. An OS-level
error (unplugged adapter) closes the port and retries opening it with back-off, so a device
that comes back (udev recreates the same symlink) is picked up without anyone's help.

A port is opened exclusively (an advisory lock, as `screen` and minicom take it), so a second
program on the same port is refused with "in use" instead of both reading half the replies.
A port that cannot be opened is reported naming the device, the URL and the likely cause
(`describe_open_error`). Whatever else goes wrong in the thread (a driver bug on a reply
nobody foresaw) is logged, reported as a DeviceFault and recovered from by reconnecting:
a driver thread never dies while it is meant to run.
"""
from __future__ import annotations

import errno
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
# URL schemes pyserial opens, with what their address must look like.
URL_SCHEMES = {"socket": "socket://HOST:PORT", "rfc2217": "rfc2217://HOST:PORT", "loop": "loop://",
               "spy": "spy://URL", "alt": "alt://URL", "hwgrep": "hwgrep://REGEXP", "cp2110": "cp2110://PATH"}

_OPEN_HINTS = {
    errno.ENOENT: "no such device: is it plugged in, and is the path right?",
    errno.ENODEV: "no such device: is it plugged in, and is the path right?",
    errno.ENXIO: "no such device: is it plugged in, and is the path right?",
    errno.EACCES: "permission denied: add the user to the 'dialout' group (or fix the udev rule)",
    errno.EPERM: "permission denied: add the user to the 'dialout' group (or fix the udev rule)",
    errno.EBUSY: "in use by another program (another tableside, a serial console, ModemManager?)",
    errno.EAGAIN: "in use by another program (another tableside, a serial console, ModemManager?)",
    errno.ENOTTY: "not a serial port",
    errno.ECONNREFUSED: "nothing listens there: is the serial bridge (ser2net) running?",
    errno.EHOSTUNREACH: "host unreachable",
    errno.ETIMEDOUT: "no answer from the serial bridge",
}


def check_url(url: object) -> str:
    """The URL if pyserial can open something of its form; ValueError saying why not."""
    if not isinstance(url, str) or not url.strip():
        raise ValueError(f"a serial port URL must be a non-empty string, got {url!r}")
    if "://" not in url:
        return url  # a device path: whether it exists is for open time (it may be plugged in later)
    scheme, rest = url.split("://", 1)
    form = URL_SCHEMES.get(scheme.lower())
    if form is None:
        raise ValueError(f"unknown URL scheme {scheme!r} in {url!r}; use a device path or one of "
                         f"{', '.join(sorted(v for v in URL_SCHEMES.values()))}")
    if scheme.lower() in ("socket", "rfc2217"):
        host, _, port = rest.partition("/")[0].partition("?")[0].rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"{url!r} is not of the form {form}")
    return url


def require_int(owner: str, key: str, value: object, lo: int, hi: int) -> int:
    """`value` if it is an integer in lo..hi; a ValueError naming the device and option if not."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{owner}: {key} must be an integer {lo}..{hi}, got {value!r}")
    return value


def _errno_of(exc: BaseException) -> int | None:
    """The OS error number behind a pyserial exception (it wraps, and sometimes stringifies)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        number = getattr(exc, "errno", None)
        if isinstance(number, int):
            return number
        if isinstance(exc, termios.error) and exc.args and isinstance(exc.args[0], int):
            return exc.args[0]
        exc = exc.__cause__ or exc.__context__
    return None


def describe_open_error(exc: BaseException) -> str:
    """Why a port did not open, with what to do about it."""
    hint = _OPEN_HINTS.get(_errno_of(exc))
    if hint is None and "exclusively lock" in str(exc):
        hint = _OPEN_HINTS[errno.EBUSY]
    return f"{exc}; {hint}" if hint else str(exc)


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
        self.name = name or self.device
        try:
            self.url = check_url(url)
        except ValueError as exc:
            raise ValueError(f"{self.name} ({self.device}): {exc}") from None
        self.emit = emit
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

    def silent_hint(self) -> str:
        """What to check when the device never answers at all (usually a setting, not a fault)."""
        return ""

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
                                     stopbits=1, timeout=READ_TIMEOUT_S, write_timeout=0.5,
                                     exclusive=True)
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
        while not self._stop.is_set():
            try:
                self._serve()
            except Exception as exc:  # a driver bug must not silently end the device's thread
                message = f"driver error ({type(exc).__name__}: {exc}); reconnecting"
                new = message != self.last_error
                if new:  # the traceback once, not at every retry
                    log.exception("%s (%s at %s): %s", self.name, self.device, self.url, message)
                self.count("errors")
                self.count("driver_errors")
                self.fault(message, force=new)
                self.count("reconnects")
                self.disconnect()
                self._stop.wait(0.1)

    def _serve(self) -> None:
        backoff = 0.02
        period = 1.0 / self.rate_hz
        next_poll = time.monotonic()
        while not self._stop.is_set():
            if not self._initialized:
                try:
                    self.connect()
                    backoff = 0.02
                except LINK_ERRORS + (ValueError,) as exc:  # ValueError: pyserial refusing the URL
                    self.disconnect()
                    self.fault(f"cannot open {self.url} for {self.name} ({self.device}): "
                               f"{describe_open_error(exc)}")
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, 0.5)
                    continue
                except ProtocolError as exc:
                    self.count("errors")
                    self.count(exc.counter)
                    hint = self.silent_hint() if isinstance(exc, DeviceTimeout) else ""
                    self.fault(f"initialization failed: {exc}" + (f"; {hint}" if hint else ""))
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
