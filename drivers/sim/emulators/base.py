"""A device emulator serving real bytes over a pty pair, with fault injection.

The driver opens `emulator.port`: a symlink in a private temp dir to the current pty slave,
the way udev gives a USB-serial adapter a stable name. `unplug` closes the pty (the driver's
next read fails like a pulled cable) and removes the link; `replug` opens a new pty and
points the same link at it. pyserial's `loop://` cannot stand in for this: drivers flush
their input before writing, which would throw the emulator's replies away.

Faults (`inject(kind, count=1, duration=None)`):
- `garbage`      random bytes before the next `count` replies (and spontaneously once);
- `truncate`     the next `count` replies cut short;
- `bad_checksum` the next `count` replies with a corrupted check value;
- `silence`      no replies for `duration` seconds (or the next `count` requests);
- `foreign_reply` the next `count` replies well-formed but answering another request or
                 coming from another device address (`foreign_reply(reply)`, per protocol);
- `vanish`       the next reply cut off mid-frame by an unplug (stays unplugged until `replug`);
- `unplug` / `replug`.
Subclasses may add their own (RoboClaw `reset`, BNO055 `over_run`).
`wire_baud` paces replies as a UART at that rate would (10 bit times a byte), for drivers whose
timeouts must allow for a slow line.
"""
from __future__ import annotations

import errno
import logging
import os
import random
import select
import shutil
import tempfile
import threading
import time
import tty
from pathlib import Path

log = logging.getLogger(__name__)

COMMON_FAULTS = ("garbage", "truncate", "bad_checksum", "silence", "foreign_reply", "vanish", "unplug", "replug")


class PtyEmulator:
    """Base: subclasses implement `handle(data) -> bytes` (replies to host bytes) and may
    override `corrupt_checksum(reply)` and `tick()` (called ~every 10 ms, for replies that
    depend on time, e.g. a PN532 waiting for a tag)."""

    name = "device"
    extra_faults: tuple[str, ...] = ()

    def __init__(self, *, link_dir: str | os.PathLike | None = None, seed: int | None = None,
                 echo: bool = False, wire_baud: int | None = None):
        self._own_dir = link_dir is None
        self._dir = Path(link_dir or tempfile.mkdtemp(prefix=f"tableside-{self.name}-"))
        self.port = str(self._dir / f"tty{self.name}")
        self.rng = random.Random(seed)
        # A half-duplex adapter (one wire for TX and RX, as on a Dynamixel TTL bus) hands the
        # host its own bytes back before the device answers.
        self.echo = echo
        # A pty moves bytes at once; a UART at `wire_baud` takes 10 bit times a byte (8N1).
        self.wire_baud = wire_baud
        self._master: int | None = None
        self._slave: int | None = None
        self._lock = threading.RLock()
        self._faults: dict[str, int] = {}
        self._silent_until = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.plugged = False
        self.requests = 0
        self.replies = 0

    # -- pty lifecycle ------------------------------------------------------------------------
    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes pass untouched
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.port + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.port)  # atomic: the driver never sees a half-made link
        self.plugged = True
        self.on_plug()

    def _unplug(self) -> None:
        self.plugged = False
        if os.path.lexists(self.port):
            os.unlink(self.port)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def on_plug(self) -> None:
        """Power-on state of the device (subclasses reset their protocol state here)."""

    def start(self) -> "PtyEmulator":
        with self._lock:
            if self._thread is not None:
                return self
            self._plug()
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=f"emu-{self.name}", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            self._unplug()
        if self._own_dir:
            shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # -- faults --------------------------------------------------------------------------------
    def inject(self, fault: str, count: int = 1, duration: float | None = None) -> None:
        if fault not in COMMON_FAULTS and fault not in self.extra_faults:
            raise ValueError(f"unknown fault {fault!r}; known: {COMMON_FAULTS + self.extra_faults}")
        with self._lock:
            if fault == "unplug":
                self._unplug()
            elif fault == "replug":
                if self.plugged:
                    self._unplug()
                self._plug()
            elif fault == "silence" and duration is not None:
                self._silent_until = time.monotonic() + duration
            elif fault == "garbage" and self._master is not None:
                self._faults["garbage"] = self._faults.get("garbage", 0) + count
                self._write(bytes(self.rng.randrange(256) for _ in range(self.rng.randint(3, 24))))
            elif fault in self.extra_faults:
                self.apply_fault(fault, count)
            else:
                self._faults[fault] = self._faults.get(fault, 0) + count

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()
            self._silent_until = 0.0

    def apply_fault(self, fault: str, count: int) -> None:
        """Subclass faults (called with the lock held)."""
        self._faults[fault] = self._faults.get(fault, 0) + count

    def take_fault(self, fault: str) -> bool:
        """Consume one pending `fault`; True if it applies to this reply."""
        n = self._faults.get(fault, 0)
        if n <= 0:
            return False
        self._faults[fault] = n - 1
        return True

    def corrupt_checksum(self, reply: bytes) -> bytes:
        """Default: flip bits of the last byte (protocols whose check value ends the frame)."""
        return reply[:-1] + bytes([reply[-1] ^ 0x5A])

    def foreign_reply(self, reply: bytes) -> bytes:
        """`reply` made into a valid frame that answers something else (per protocol)."""
        raise NotImplementedError(f"{self.name} emulator has no foreign_reply fault")

    def _shape(self, reply: bytes) -> bytes:
        """Apply pending per-reply faults to one reply."""
        if not reply:
            return reply
        if self.take_fault("foreign_reply"):
            reply = self.foreign_reply(reply)
        if self.take_fault("bad_checksum"):
            reply = self.corrupt_checksum(reply)
        if self.take_fault("truncate"):
            reply = reply[: max(1, len(reply) // 2)]
        if self.take_fault("garbage"):
            reply = bytes(self.rng.randrange(256) for _ in range(self.rng.randint(1, 12))) + reply
        return reply

    # -- I/O loop ---------------------------------------------------------------------------------
    def handle(self, data: bytes) -> bytes | list[bytes]:
        """Host bytes in, zero or more replies out (each reply gets faults applied on its own)."""
        raise NotImplementedError

    def tick(self) -> bytes:
        return b""

    def send(self, reply: bytes) -> None:
        """Write one reply (faults applied) unless silenced."""
        if not reply:
            return
        with self._lock:
            if time.monotonic() < self._silent_until or self.take_fault("silence"):
                return
            self.replies += 1
            reply = self._shape(reply)
            if self.take_fault("vanish"):
                self._write(reply[: max(1, len(reply) // 2)])
                time.sleep(0.02)  # let the driver take the first half in
                self._unplug()  # the cable pulled while the frame was on the wire
                return
            self._write(reply)

    def _write(self, data: bytes) -> None:
        if self._master is None:
            return
        if self.wire_baud and len(data) > 1:
            began, byte_s = time.monotonic(), 10.0 / self.wire_baud
            for i in range(len(data)):  # each byte when the line has carried it, never sooner
                delay = began + (i + 1) * byte_s - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                self._write_now(data[i:i + 1])
            return
        if self.wire_baud:
            time.sleep(10.0 / self.wire_baud)
        self._write_now(data)

    def _write_now(self, data: bytes) -> None:
        if self._master is None:
            return
        try:
            os.write(self._master, data)
        except BlockingIOError:
            log.debug("%s: driver not reading; %d bytes dropped", self.name, len(data))
        except OSError as exc:
            if exc.errno not in (errno.EIO, errno.EBADF):
                raise

    def _run(self) -> None:
        while not self._stop.is_set():
            master = self._master
            if master is None:
                self._stop.wait(0.01)
                continue
            try:
                ready, _, _ = select.select([master], [], [], 0.01)
            except (OSError, ValueError):  # fd closed by unplug in the meantime
                continue
            data = b""
            if ready:
                try:
                    data = os.read(master, 4096)
                except (BlockingIOError, InterruptedError):
                    data = b""
                except OSError:
                    continue
            try:
                with self._lock:
                    if master is not self._master:
                        continue
                    if data:
                        self.requests += 1
                        if self.echo:
                            self._write(data)
                        replies = self.handle(data)
                        for reply in ([replies] if isinstance(replies, (bytes, bytearray)) else replies or ()):
                            self.send(bytes(reply))
                    late = self.tick()
                    if late:
                        self.send(late)
            except Exception:  # an emulator bug must not kill the port silently
                log.exception("%s emulator failed handling %r", self.name, data)
