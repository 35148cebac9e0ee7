"""Login throttling: a token bucket per client address and per user name, spent only by failures.

A guesser gets `burst` wrong tokens, then one more every `refill_s` seconds, whichever address or name
it rotates (both buckets must have a token). A successful login spends nothing. Memory is bounded:
at most `max_keys` buckets, the least recently touched evicted first (a full bucket is the default,
so forgetting one loses nothing).
"""
from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from typing import Callable, Iterable


class LoginThrottle:
    def __init__(self, burst: int = 5, refill_s: float = 12.0, max_keys: int = 10_000,
                 clock: Callable[[], float] = time.monotonic):
        if burst < 1 or refill_s <= 0 or max_keys < 2:
            raise ValueError("burst >= 1, refill_s > 0 and max_keys >= 2")
        self.burst, self.refill_s, self.max_keys, self._clock = float(burst), float(refill_s), max_keys, clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()   # key -> (tokens, stamp)
        self._lock = threading.Lock()

    def _level(self, key: str, now: float) -> float:
        tokens, stamp = self._buckets.get(key, (self.burst, now))
        return min(self.burst, tokens + (now - stamp) / self.refill_s)

    def retry_after(self, keys: Iterable[str]) -> int:
        """Whole seconds until every key has a token again (0: the attempt may go ahead)."""
        now = self._clock()
        with self._lock:
            wait = max((1.0 - self._level(k, now)) * self.refill_s for k in keys)
        return 0 if wait <= 0 else max(1, math.ceil(wait))

    def failed(self, keys: Iterable[str]) -> None:
        now = self._clock()
        with self._lock:
            for k in keys:
                self._buckets[k] = (max(0.0, self._level(k, now) - 1.0), now)
                self._buckets.move_to_end(k)
            while len(self._buckets) > self.max_keys:
                self._buckets.popitem(last=False)

    def __len__(self) -> int:
        return len(self._buckets)
