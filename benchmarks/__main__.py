"""``python -m benchmarks [--quick] [--json FILE] [--only NAME ...]``: every benchmark, one JSON document.

Every ``benchmarks/bench_*.py`` module with a ``main()`` is a benchmark. Each runs in a child process of its own,
so that one benchmark's side effects (``cv2.setNumThreads``, CPU pinning, a peak-memory reading) do not reach the
next and a crash, a hang or a ``sys.exit`` in one is reported while the others still run. The child's output goes
straight to this terminal, framed by a header and a status line; ``main()``'s returned dict is collected.

Arguments a benchmark gets:

- full run: none — ``main()`` with the command line empty;
- ``--quick``: only the modules in :data:`QUICK`, each with its entry there: a list is the module's command line
  (``main()`` reads it from ``sys.argv``), a dict its keyword arguments. The others are reported as skipped.

The JSON document (``--json FILE``, format :data:`FORMAT`)::

    {"format": 1, "date_utc": "...", "quick": true, "command": [...], "machine": {...},
     "benchmarks": {"bench_x": {"status": "ok", "seconds": 12.3, "args": [...], "result": {...}},
                    "bench_y": {"status": "failed", "seconds": 0.4, "args": [], "result": null, "error": "..."}},
     "load_average_after": [1.2, 0.9, 0.8]}

``status`` is ``ok``, ``failed`` (an exception, a non-zero exit, no ``main()``, a result that is not a dict),
``timeout``, ``missing`` (``--only`` named a module that does not exist) or ``skipped`` (not in the quick set).
Non-finite floats become ``null``. The exit code is 0 when nothing failed and 1 otherwise; timings never
decide it. ``docs/benchmarks.md`` says what each number means.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib
import importlib.metadata
import json
import math
import os
import pkgutil
import platform
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["FORMAT", "QUICK", "BenchmarkRun", "discover", "machine_info", "run_benchmarks", "main"]

FORMAT = 1
DEFAULT_TIMEOUT_S = 1800.0
_PREFIX = "bench_"

#: The quick set (``--quick``): module → its arguments (list: command line, dict: keyword arguments of ``main``).
#: Every stage the issue asks numbers for, with shorter runs; the simulator's own benchmarks (render, simulate)
#: are left to the full run. A few minutes on two shared cores.
QUICK: dict[str, list | dict] = {
    "bench_gaze_intersection": {"runs": 10},
    "bench_depth_format": [],
    "bench_eye_openness": [],
    "bench_eye_events": ["--scenario", "marker-selection", "--scenario", "pick-and-place"],
    "bench_goal_latency": ["--quick"],
    "bench_localization": ["--speed", "--frames", "20"],
    "bench_marker_tracking": ["--frames", "20"],
    "bench_marker_depth": ["--frames", "20"],
    "bench_scaling": ["--quick"],
    "bench_replay": ["--duration", "10", "--no-profile"],
    "bench_end_to_end": ["--quick"],
    "bench_sim_arm": [],
    "bench_goal_accuracy": ["--quick"],
}

_CHILD = "import sys; from benchmarks.__main__ import run_child; sys.exit(run_child(*sys.argv[1:]))"


@dataclass
class BenchmarkRun:
    """The outcome of one benchmark."""

    name: str
    status: str  #: ok, failed, timeout, missing, skipped
    seconds: float = 0.0
    args: list | dict = field(default_factory=list)
    result: dict | None = None
    error: str = ""

    def as_dict(self) -> dict:
        out = {"status": self.status, "seconds": round(self.seconds, 3), "args": self.args, "result": self.result}
        if self.error:
            out["error"] = self.error
        return out


# --- finding benchmarks ----------------------------------------------------------------------------------------


def discover(package: str = "benchmarks") -> list[str]:
    """Names of the ``bench_*`` modules of ``package``, sorted (the modules are not imported)."""
    pkg = importlib.import_module(package)
    return sorted(m.name for m in pkgutil.iter_modules(pkg.__path__) if m.name.startswith(_PREFIX) and not m.ispkg)


def _canonical(name: str) -> str:
    name = name.removesuffix(".py").rsplit(".", 1)[-1]
    return name if name.startswith(_PREFIX) else _PREFIX + name


# --- the machine -----------------------------------------------------------------------------------------------


def _cpuinfo() -> tuple[str | None, int | None]:
    """CPU model and physical core count from ``/proc/cpuinfo`` (None where unknown)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return (platform.processor() or None), None
    model, cores, physical = None, set(), None
    for line in text.splitlines():
        key, _, value = (part.strip() for part in line.partition(":"))
        if key == "model name" and model is None:
            model = value
        elif key == "physical id":
            physical = value
        elif key == "core id":
            cores.add((physical, value))
    return model or platform.processor() or None, (len(cores) or None)


def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git(repo: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def machine_info(repo: Path | None = None) -> dict:
    """CPU, cores, memory, OS, Python and library versions, the git commit: what a number depends on."""
    repo = repo or Path(__file__).resolve().parents[1]
    model, physical = _cpuinfo()
    try:
        memory_gb = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        memory_gb = None
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    commit = _git(repo, "rev-parse", "HEAD")
    changes = _git(repo, "status", "--porcelain", "--untracked-files=no")
    return {
        "cpu": model,
        "logical_cpus": os.cpu_count(),
        "usable_cpus": usable,
        "physical_cores": physical,
        "memory_gb": memory_gb,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "packages": {name: _version(name) for name in
                     ("numpy", "opencv-python-headless", "eclipse-zenoh", "msgpack", "scipy", "pyzmq")},
        "git_commit": commit,
        "git_dirty": None if changes is None else bool(changes),
        "load_average": _load_average(),
    }


def _load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


# --- JSON ------------------------------------------------------------------------------------------------------


def jsonable(value):
    """``value`` as plain JSON types: numpy scalars and arrays unpacked, tuples as lists, keys as strings,
    non-finite floats as None; anything else as its ``repr``."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    for method in ("tolist", "item"):  # numpy arrays and scalars without importing numpy here
        if hasattr(value, method):
            return jsonable(getattr(value, method)())
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return repr(value)


# --- the child process -----------------------------------------------------------------------------------------


def run_child(module: str, args_json: str, result_path: str) -> int:
    """Import ``module``, call its ``main()`` with the arguments, write ``{"result": ...}`` or ``{"error": ...}``."""
    args = json.loads(args_json)

    def write(payload: dict) -> None:
        Path(result_path).write_text(json.dumps(jsonable(payload)))

    try:
        main = getattr(importlib.import_module(module), "main", None)
        if not callable(main):
            write({"error": f"{module} has no main()"})
            return 3
        sys.argv = [module] + (list(args) if isinstance(args, list) else [])
        result = main(**args) if isinstance(args, dict) else main()
    except SystemExit as exc:  # argparse refusing the arguments, or the module exiting instead of returning
        write({"error": f"{module} exited with {exc.code!r} instead of returning a result"})
        return 1
    except BaseException as exc:
        traceback.print_exc()
        write({"error": f"{type(exc).__name__}: {exc}"})
        return 1
    if not isinstance(result, dict):
        write({"error": f"main() returned {type(result).__name__}, not a dict"})
        return 1
    write({"result": result})
    return 0


def _run_one(name: str, package: str, args, timeout_s: float) -> BenchmarkRun:
    with tempfile.TemporaryDirectory(prefix="bench-") as tmp:
        result_path = Path(tmp) / "result.json"
        t0 = time.monotonic()
        # A session of its own: on a timeout the whole group goes, with any process the benchmark started.
        child = subprocess.Popen([sys.executable, "-c", _CHILD, f"{package}.{name}", json.dumps(args),
                                  str(result_path)], start_new_session=True)
        try:
            code = child.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _kill_group(child)
            return BenchmarkRun(name, "timeout", time.monotonic() - t0, args,
                                error=f"no result after {timeout_s:.0f} s; killed")
        except BaseException:  # Ctrl-C: take the child down with us
            _kill_group(child)
            raise
        seconds = time.monotonic() - t0
        try:
            payload = json.loads(result_path.read_text())
        except (OSError, ValueError):
            payload = {"error": f"the benchmark process ended with exit code {code} without a result"}
    if "result" in payload and code == 0:
        return BenchmarkRun(name, "ok", seconds, args, result=payload["result"])
    return BenchmarkRun(name, "failed", seconds, args, error=payload.get("error") or f"exit code {code}")


def _kill_group(child: subprocess.Popen) -> None:
    try:
        os.killpg(child.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    child.wait()


# --- the run ---------------------------------------------------------------------------------------------------


def run_benchmarks(names: list[str] | None = None, *, package: str = "benchmarks", quick: bool = False,
                   quick_args: dict | None = None, timeout_s: float = DEFAULT_TIMEOUT_S, out=sys.stdout
                   ) -> list[BenchmarkRun]:
    """Run the named benchmarks (all discovered ones when None) one after the other; never raises for one of them.

    Parameters
    ----------
    names : list of str, optional
        Module names, with or without the ``bench_`` prefix.
    quick : bool
        Only the modules in ``quick_args`` (default :data:`QUICK`), with their arguments there.
    """
    table = QUICK if quick_args is None else quick_args
    known = discover(package)
    wanted = known if names is None else list(dict.fromkeys(_canonical(n) for n in names))
    runs = []
    for name in wanted:
        if name not in known:
            run = BenchmarkRun(name, "missing", error=f"no module {package}.{name} (known: {', '.join(known)})")
        elif quick and name not in table:
            run = BenchmarkRun(name, "skipped", error="not in the quick set")
        else:
            args = table[name] if quick else []
            print(f"\n=== {name} {_describe(args)}===", file=out, flush=True)
            run = _run_one(name, package, args, timeout_s)
        line = f"--- {name}: {run.status}" + (f" in {run.seconds:.1f} s" if run.seconds else "")
        print(line + (f": {run.error}" if run.error else ""), file=out, flush=True)
        runs.append(run)
    return runs


def _describe(args) -> str:
    if not args:
        return ""
    if isinstance(args, dict):
        return "(" + ", ".join(f"{k}={v!r}" for k, v in args.items()) + ") "
    return "(" + " ".join(map(str, args)) + ") "


def document(runs: list[BenchmarkRun], machine: dict, *, quick: bool, command: list[str]) -> dict:
    """The JSON document of a run (see the module docstring)."""
    return jsonable({
        "format": FORMAT,
        "date_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "quick": quick,
        "command": command,
        "machine": machine,
        "benchmarks": {run.name: run.as_dict() for run in runs},
        "load_average_after": _load_average(),
    })


def _summary(runs: list[BenchmarkRun], machine: dict, out) -> None:
    packages = machine["packages"]
    print(f"\n=== summary: {machine['cpu']}, {machine['usable_cpus']} of {machine['logical_cpus']} CPUs usable, "
          f"load {machine['load_average']}, Python {machine['python']}, numpy {packages['numpy']}, "
          f"opencv {packages['opencv-python-headless']}, zenoh {packages['eclipse-zenoh']}, "
          f"commit {(machine['git_commit'] or 'unknown')[:10]}{' (dirty)' if machine['git_dirty'] else ''}",
          file=out)
    for run in runs:
        print(f"  {run.name:<28} {run.status:<8} {run.seconds:8.1f} s  {run.error}".rstrip(), file=out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick set with shorter runs (QUICK)")
    parser.add_argument("--json", metavar="FILE", help="write the results and the machine info to FILE")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="only these (bench_x or x)")
    parser.add_argument("--list", action="store_true", help="list the benchmarks and their quick arguments")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                        help=f"per benchmark (default {DEFAULT_TIMEOUT_S:.0f} s)")
    parser.add_argument("--package", default="benchmarks", help="where the bench_*.py modules are")
    args = parser.parse_args(argv)
    if args.list:
        for name in discover(args.package):
            quick = (_describe(QUICK[name]) or "(no arguments) ") if name in QUICK else "(not in the quick set) "
            print(f"{name:<28} quick: {quick}")
        return 0
    machine = machine_info()
    runs = run_benchmarks(args.only, package=args.package, quick=args.quick, timeout_s=args.timeout)
    _summary(runs, machine, sys.stdout)
    if args.json:
        doc = document(runs, machine, quick=args.quick, command=sys.argv[1:] if argv is None else list(argv))
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
        print(f"results written to {args.json}")
    return 0 if all(run.status in ("ok", "skipped") for run in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
