"""Strategies shared by the geometry tests (kept here, not in tests/conftest.py)."""
from __future__ import annotations

import math

from hypothesis import strategies as st

from backend.localization.frames import SE2, SE3, rot_x, rot_y, rot_z

finite = dict(allow_nan=False, allow_infinity=False)
coords = st.floats(-20.0, 20.0, **finite)
angles = st.floats(-math.pi, math.pi, **finite)
wild_angles = st.floats(-50.0, 50.0, **finite)


@st.composite
def se2s(draw, extent: float = 20.0) -> SE2:
    return SE2(draw(st.floats(-extent, extent, **finite)), draw(st.floats(-extent, extent, **finite)),
               draw(angles))


@st.composite
def se3s(draw) -> SE3:
    R = rot_z(draw(angles)) @ rot_y(draw(angles)) @ rot_x(draw(angles))
    return SE3(R, [draw(coords), draw(coords), draw(coords)])
