"""Kinova Jaco² backend: ctypes binding of the vendor command layer, run in a supervised worker process.

- ``layouts``: ctypes Structures checked against the reference layout, known library hashes.
- ``raw``: ``load_library(path)`` and the bound vendor functions with typed errors (worker side).
- ``worker``: the child process and its vendor call sequences (``KinovaSession``).
- ``client``: starting, timing out, killing the worker (``WorkerProcess``).
- ``kinova_arm``: ``KinovaArm``, the ``Arm`` implementation the daemon uses.

``KinovaArm`` and ``EthernetSettings`` are imported lazily so that the worker process, which imports
this package, does not pay for numpy.
"""

from __future__ import annotations

__all__ = ["KinovaArm", "EthernetSettings"]


def __getattr__(name: str):
    if name in __all__:
        from robot_daemon.kinova import kinova_arm

        return getattr(kinova_arm, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
