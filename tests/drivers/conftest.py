"""Fixtures of the driver tests: emulators over real pty pairs and event collection helpers."""
from __future__ import annotations

import queue
import time

import pytest

from drivers import tag_format
from drivers.sim.emulators.pn532 import ntag213_memory

UID = bytes.fromhex("04A1B2C3D4E5F6")
MAP_ID = 903
BOUNDS = (0.0, 0.0, 12.0, 9.0)


class Collector:
    """The `emit` callable of a driver: a queue with helpers to wait for events."""

    def __init__(self) -> None:
        self.q: queue.Queue = queue.Queue()
        self.seen: list = []

    def __call__(self, event) -> None:
        self.q.put(event)

    # A generous default: it only bounds a wait that fails anyway, and a shared CI machine under a
    # load average of 13 starved the emulator threads past 3 s (the head-servo tests, twice).
    def wait_for(self, predicate, timeout: float = 10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                event = self.q.get(timeout=0.05)
            except queue.Empty:
                continue
            self.seen.append(event)
            if predicate(event):
                return event
        raise AssertionError(f"no matching event within {timeout} s; last seen {self.seen[-5:]}")

    def drain(self) -> list:
        out = []
        while True:
            try:
                out.append(self.q.get_nowait())
            except queue.Empty:
                break
        self.seen.extend(out)
        return out


@pytest.fixture
def collector() -> Collector:
    return Collector()


@pytest.fixture
def tag_memory() -> bytes:
    return ntag213_memory(UID, tag_format.encode_record(MAP_ID, 4.25, 3.5))


def _wait_until(predicate, timeout: float = 10.0, interval: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


@pytest.fixture
def wait_until():
    """Poll `predicate` until true or `timeout` seconds pass; returns the last result."""
    return _wait_until
