"""``gaze-robot``: one command line with subcommands.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``.
Those modules keep their heavy imports inside ``run`` so ``gaze-robot --help`` stays fast and a
missing optional dependency of one subcommand cannot break the others.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: name -> (module, one-line help). Add a subcommand by adding a line here.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "calibrate-blinks": ("pupil_plugin.calibrate_blinks_cli", "fit a per-user blink profile from a cued recording"),
    "simulate": ("pupil_plugin.simulate_cli", "generate a simulated Pupil recording with ground truth"),
    "install-plugin": ("pupil_plugin.install_plugin_cli", "install the Pupil Capture/Player plugin for Pupil's Python"),
    "replay": ("pupil_plugin.replay_cli", "run the pipeline over a recording; write its outputs and a report"),
    "demo": ("pupil_plugin.demo_cli", "simulated pick-and-place end to end: recording, daemon, arm, report"),
    "fit-depth": ("pupil_plugin.fit_depth_cli", "fit the depth correction polynomial from captures of a wall"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gaze-robot", description="Steer a robot arm with your eyes.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        importlib.import_module(module_name).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
