"""/api/ws pacing that does not need a real socket: the app-level sync echo (flow control on any ASGI
server, here Starlette's TestClient, which offers no protocol ping), the stream's options and settings."""
from __future__ import annotations

import time

import pytest

from backend.api.ws import StreamRequestError, stream_options
from backend.settings import Settings, SettingsError
from service_support import make_pose


def _client_subscription(svc):
    deadline = time.time() + 5
    while time.time() < deadline:
        subs = [s for s in svc.bus._subs if s is not svc.runtime.recorder._sub]
        if subs:
            return subs[0]
        time.sleep(0.01)
    raise AssertionError("the WebSocket never subscribed")


def test_sync_client_gets_nothing_more_until_it_echoes_and_then_only_the_newest(svc):
    with svc.client.websocket_connect("/api/ws?sync=1") as ws:
        sub = _client_subscription(svc)
        svc.bus.publish_pose(make_pose("r1", stamp=1.0))
        assert ws.receive_json()["stamp"] == 1.0
        sync = ws.receive_json()
        assert sync["type"] == "sync" and isinstance(sync["seq"], int)
        for i in range(2, 300):
            svc.bus.publish_pose(make_pose("r1", stamp=float(i)))
        svc.bus.publish_event("map", {"version": 7})
        time.sleep(0.3)
        assert sub.pending() == 2             # unsent: the newest pose and the map event wait for the echo
        ws.send_json({"type": "sync", "seq": sync["seq"] + 1})   # not the one asked for
        ws.send_text("not json")
        time.sleep(0.2)
        assert sub.pending() == 2
        ws.send_json(sync)
        assert ws.receive_json() == {"type": "map", "version": 7}
        assert ws.receive_json()["stamp"] == 299.0       # the 297 in between were coalesced
        nxt = ws.receive_json()
        assert nxt["type"] == "sync" and nxt["seq"] == sync["seq"] + 1


def test_stream_options_come_from_the_query_within_limits():
    assert stream_options({}, 20.0, 62.5) == (20.0, False)
    assert stream_options({"rate": "7.5", "sync": "1"}, 20.0, 62.5) == (7.5, True)
    assert stream_options({"sync": "false"}, 3.0, 62.5) == (3.0, False)
    for bad in ({"rate": "70"}, {"rate": "0.1"}, {"rate": "-1"}, {"rate": "inf"}, {"rate": ""},
                {"rate": "1e999"}, {"sync": "2"}):
        with pytest.raises(StreamRequestError):
            stream_options(bad, 20.0, 62.5)


def test_ws_rate_settings_are_checked():
    assert Settings.load(env={"TABLESIDE_WS_RATE_HZ": "10"}).ws_rate_hz == 10.0
    for env in ({"TABLESIDE_WS_RATE_HZ": "0"}, {"TABLESIDE_WS_RATE_HZ": "nan"}, {"TABLESIDE_WS_RATE_HZ": "fast"},
                {"TABLESIDE_WS_RATE_HZ": "30", "TABLESIDE_WS_MAX_RATE_HZ": "25"},
                {"TABLESIDE_WS_FLOW_CONTROL": "perhaps"}):
        with pytest.raises(SettingsError):
            Settings.load(env=env)


def test_a_refused_rate_is_a_json_422_before_the_handshake(svc):
    from starlette.testclient import WebSocketDenialResponse

    with pytest.raises(WebSocketDenialResponse) as refused:
        with svc.client.websocket_connect("/api/ws?rate=500"):
            pass
    assert refused.value.status_code == 422 and "between 0.5 and 62.5" in refused.value.json()["detail"]


def test_stream_registry_counts_a_client_as_waiting_only_past_its_rate_wait():
    from backend.api.ws import StreamRegistry

    reg = StreamRegistry()
    fast, slow = reg.open("ping", 20.0), reg.open("rate", 0.5)
    reg.sent(fast)
    reg.sent(slow)                        # sleeping out its 2 s period: not waiting for anyone
    reg.waiting(fast)                     # due again, its pong not back
    time.sleep(0.12)
    snap = reg.snapshot(slow_after_s=0.1)
    assert snap["clients"] == 2 and snap["by_flow"] == {"ping": 1, "rate": 1}
    assert snap["waiting_over_1s"] == 1 and snap["longest_wait_s"] >= 0.1
    reg.confirmed(fast)
    reg.close(slow)
    assert reg.snapshot(slow_after_s=0.1) == {"clients": 1, "by_flow": {"ping": 1}, "waiting_over_1s": 0,
                                             "longest_wait_s": 0.0}
