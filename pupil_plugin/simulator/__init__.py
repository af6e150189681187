"""Deterministic simulated workspace: RGB-D world camera, eye camera, gaze, written as Pupil recordings."""
