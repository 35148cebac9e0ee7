"""The simulated restaurant: kinematics, rendered stereo pixels and wire-level device emulators."""
