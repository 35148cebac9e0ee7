"""Property: however late each fix arrives (within the history), the estimate is the one an
in-order stream gives — the history re-prediction is exact, not an approximation."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from backend.localization.estimator import Estimator, EstimatorConfig
from engine_synthetic import WHEEL_BASE, SyntheticRun


def stream(seed: int):
    run = SyntheticRun(seed)
    items = []          # (step index, measurement); fixes carry the index they were captured at
    for k in range(120):
        items.append((k, run.step()))
        items.append((k, run.gyro()))
        if k % 10 == 0:
            f = run.fix()
            if f is not None:
                items.append((k, f))
    return items


STREAMS = {seed: stream(seed) for seed in (21, 22)}


def final(measurements) -> dict:
    est = Estimator(EstimatorConfig(wheel_base=WHEEL_BASE))
    for m in measurements:
        est.process(m)
    return est.pose()


@settings(max_examples=15, deadline=None)
@given(seed=st.sampled_from(sorted(STREAMS)), delays=st.lists(st.integers(0, 60), min_size=12, max_size=12))
def test_late_fixes_give_the_in_order_estimate(seed, delays):
    items = STREAMS[seed]
    in_order = final([m for _, m in items])
    # Re-order: each fix arrives `delay` steps (20 ms each, ≤ 1.2 s) after its capture.
    arrivals, fix_i = [], 0
    for pos, (k, m) in enumerate(items):
        if m.kind in ("landmark", "landmarks"):
            arrivals.append((k + delays[fix_i % len(delays)] + 0.5, pos, m))
            fix_i += 1
        else:
            arrivals.append((k, pos, m))
    arrivals.sort(key=lambda a: (a[0], a[1]))
    late = final([m for _, _, m in arrivals])
    assert late["mode"] == in_order["mode"]
    assert np.allclose([late["x"], late["y"], late["yaw"]], [in_order["x"], in_order["y"], in_order["yaw"]],
                       atol=1e-9)
    assert np.allclose(late["cov"], in_order["cov"], atol=1e-12)
