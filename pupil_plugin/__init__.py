"""Tracker side of gaze-robot-control: perception core, Pupil recording I/O, simulator, Pupil host plugins.

Importing this package has no side effects: Pupil Capture imports plugin files in three processes.
"""
