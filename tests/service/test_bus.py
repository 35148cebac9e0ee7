"""The bus: thread-safe publishing, per-client coalescing, bounded event queues."""
from __future__ import annotations

import asyncio
import threading

from backend.bus import Bus
from service_support import make_pose


def test_slow_subscriber_gets_only_the_latest_pose_per_robot():
    bus = Bus()
    sub = bus.subscribe()
    for i in range(5000):
        bus.publish_pose(make_pose("r1", stamp=float(i)))
        bus.publish_pose(make_pose("r2", stamp=float(i) + 0.5))
    batch = sub.drain()
    assert [(m["robot"], m["stamp"]) for m in batch] == [("r1", 4999.0), ("r2", 4999.5)]
    assert sub.coalesced_poses == 2 * 5000 - 2
    assert sub.drain() == []
    assert bus.latest_pose("r1")["stamp"] == 4999.0 and bus.latest_pose("nobody") is None


def test_events_are_bounded_and_drops_counted():
    bus = Bus()
    sub = bus.subscribe(max_events=10)
    for v in range(25):
        bus.publish_event("map", {"version": v})
    batch = sub.drain()
    assert [m["version"] for m in batch] == list(range(15, 25))
    assert sub.dropped_events == 15


def test_malformed_poses_are_dropped_not_delivered():
    bus = Bus()
    sub = bus.subscribe()
    bus.publish_pose({"x": 1})                                   # no robot
    bus.publish_pose(make_pose(x=float("inf")))                  # impossible coordinate
    bus.publish_pose({**make_pose(), "cov": [1, 0, 0]})          # not 3×3
    assert sub.drain() == [] and bus.rejected_poses == 3 and bus.latest_pose("r1") is None


def test_new_subscriber_starts_from_latest_and_close_unsubscribes():
    bus = Bus()
    bus.publish_pose(make_pose("r1", stamp=1.0))
    sub = bus.subscribe()
    assert sub.drain()[0]["stamp"] == 1.0
    sub.close()
    assert bus.subscriber_count == 0
    bus.publish_pose(make_pose("r1", stamp=2.0))
    assert sub.drain() == []


def test_async_subscriber_wakes_on_publish_from_threads():
    bus = Bus()

    async def main():
        sub = bus.subscribe()
        got = []

        def publisher():
            for i in range(200):
                bus.publish_pose(make_pose("r1", stamp=float(i)))
            bus.publish_event("map", {"version": 9})

        threading.Thread(target=publisher).start()
        def done():
            stamps = [m["stamp"] for m in got if m["type"] == "pose"]
            return any(m["type"] == "map" for m in got) and stamps and stamps[-1] == 199.0

        while not done():
            got.extend(await asyncio.wait_for(sub.next_batch(), timeout=5))
        sub.close()
        return got

    got = asyncio.run(main())
    stamps = [m["stamp"] for m in got if m["type"] == "pose"]
    assert stamps == sorted(stamps) and stamps[-1] == 199.0 and len(stamps) <= 200
    assert {"type": "map", "version": 9} in got


def test_messages_are_serialised_once_and_numpy_values_are_json():
    import json

    import numpy as np

    bus = Bus()
    a, b = bus.subscribe(), bus.subscribe()
    bus.publish_pose({**make_pose(), "cov": list(np.eye(3, dtype=np.float32).reshape(-1)), "x": np.float32(1.5)})
    ta, tb = a.drain_text(), b.drain_text()
    assert ta[0] is tb[0]                                   # one string shared by every client
    assert json.loads(ta[0])["x"] == 1.5 and json.loads(ta[0])["cov"][0] == 1.0
    bus.publish_event("localization", {"residual": object()})   # str() fallback, still JSON
    bus.publish_event("localization", {"residual": float("nan")})  # not JSON: dropped
    assert [json.loads(t)["type"] for t in a.drain_text()] == ["localization"]


def test_rest_pose_json_is_the_pose_model_exactly_and_follows_each_publish():
    import json

    import numpy as np

    from backend.api.schemas import Pose

    bus = Bus()
    assert bus.latest_pose_json("r1") is None
    pose = {**make_pose("r1", stamp=5), "x": np.float64(1.25), "seq": 17, "debug": {"k": 1}}
    bus.publish_pose(pose)
    first = bus.latest_pose_json("r1")
    assert json.loads(first) == Pose.model_validate(pose).model_dump()          # no seq, no debug; stamp a float
    assert bus.latest_pose_json("r1") is first                                   # serialised once per pose
    bus.publish_pose(make_pose("r1", stamp=6.0, x=2.0))
    assert json.loads(bus.latest_pose_json("r1"))["x"] == 2.0
    bus.publish_pose(make_pose("r1", stamp=7.0, x=float("nan")))                 # refused: the last good one stays
    assert json.loads(bus.latest_pose_json("r1"))["stamp"] == 6.0


def test_lost_drops_a_pending_stale_pose_and_a_new_subscriber_gets_none():
    bus = Bus()
    sub = bus.subscribe()
    bus.publish_pose(make_pose("r1", stamp=1.0))
    bus.publish_pose(make_pose("r2", stamp=1.0))
    bus.mark_lost("r1", 1.5, "no pose")
    batch = sub.drain()
    # r1's pose was pending when it was lost: the client gets the `lost`, never that pose.
    assert [(m["type"], m["robot"]) for m in batch] == [("lost", "r1"), ("pose", "r2")]
    assert bus.latest_pose("r1") is None and bus.latest_pose_json("r1") is None
    assert [m["robot"] for m in bus.subscribe().drain()] == ["r2"]
    bus.publish_pose(make_pose("r1", stamp=2.0))
    assert bus.lost("r1") is None and bus.latest_pose("r1")["stamp"] == 2.0
