"""The robot side: Zenoh goal intake, safety envelope, arm backends (simulated Jaco², Kinova C API)."""
