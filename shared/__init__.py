"""Shared by the tracker and the robot daemon: geometry, messages and codec, key expressions, transport config."""
