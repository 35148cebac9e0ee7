"""The simulated restaurant: kinematics, rendered stereo pixels and wire-level device emulators.

The heavy parts load on first use (PEP 562), so importing `drivers.sim.emulators` stays cheap:
`from drivers.sim import generate_log, SimRestaurant, demo_map` works as well.
"""

_EXPORTS = {
    "generate_log": "drivers.sim.generate",
    "SimRestaurant": "drivers.sim.restaurant",
    "SimRobot": "drivers.sim.restaurant",
    "demo_map": "drivers.sim.demo",
    "demo_robot": "drivers.sim.demo",
    "write_demo_files": "drivers.sim.demo",
}


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'drivers.sim' has no attribute {name!r}")
    import importlib
    return getattr(importlib.import_module(module), name)
