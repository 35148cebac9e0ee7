"""Login throttling: per address and per name, 429 + Retry-After, successes free, memory bounded."""
from __future__ import annotations

from backend.api.throttle import LoginThrottle


def test_guessing_is_throttled_with_retry_after_and_a_message(svc):
    codes = [svc.client.post("/api/auth/login", json={"name": "admin1", "token": f"guess-{i}"}).status_code
             for i in range(8)]
    assert codes[:5] == [401] * 5 and codes[5:] == [429] * 3
    r = svc.client.post("/api/auth/login", json={"name": "admin1", "token": svc.tokens["admin"]})
    assert r.status_code == 429                    # throttled before the token is checked: no oracle
    assert 1 <= int(r.headers["retry-after"]) <= 12
    assert "wait" in r.json()["detail"] and r.json()["retry_after_s"] == int(r.headers["retry-after"])
    assert "tableside_session" not in r.cookies


def test_successful_logins_spend_nothing(svc):
    for _ in range(20):
        r = svc.client.post("/api/auth/login", json={"name": "viewer1", "token": svc.tokens["viewer"]})
        assert r.status_code == 200


def test_one_name_under_attack_throttles_that_name_from_anywhere():
    clock = [0.0]
    t = LoginThrottle(burst=3, refill_s=10.0, clock=lambda: clock[0])
    for i in range(3):
        assert t.retry_after([f"address:10.0.0.{i}", "name:admin1"]) == 0
        t.failed([f"address:10.0.0.{i}", "name:admin1"])
    assert t.retry_after(["address:10.0.0.99", "name:admin1"]) == 10   # a fresh address does not help
    assert t.retry_after(["address:10.0.0.99", "name:waiter"]) == 0    # other people are not locked out
    clock[0] = 10.0
    assert t.retry_after(["address:10.0.0.99", "name:admin1"]) == 0    # one token back after refill_s
    t.failed(["address:10.0.0.99", "name:admin1"])
    assert t.retry_after(["address:10.0.0.98", "name:admin1"]) == 10


def test_memory_is_bounded_whatever_the_attacker_rotates():
    t = LoginThrottle(burst=5, refill_s=12.0, max_keys=100)
    for i in range(10_000):
        t.failed([f"address:{i}", f"name:user{i}"])
    assert len(t) == 100
