"""``python -m benchmarks`` on a package of fake benchmarks: discovery, arguments, the JSON document, and one
benchmark failing, crashing, hanging or missing without stopping the others. Nothing here looks at a timing."""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.__main__ import QUICK, discover, jsonable, machine_info, run_benchmarks

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "fakebench"

FAKES = {
    "__init__.py": "",
    "helper.py": "def main():\n    raise AssertionError('not a benchmark: must not run')\n",
    "bench_ok.py": """
        import argparse
        import numpy as np

        def main(argv=None):
            parser = argparse.ArgumentParser()
            parser.add_argument("--n", type=int, default=1)
            args = parser.parse_args(argv)
            print("ok section output", flush=True)
            return {"n": args.n, "values": np.arange(args.n), "ratio": np.float64(2.5), "bad": float("nan"),
                    "pair": (1, 2)}
    """,
    "bench_kw.py": """
        def main(runs: int = 5):
            return {"runs": runs}
    """,
    "bench_fail.py": """
        def main():
            print("fail section output", flush=True)
            raise ValueError("boom")
    """,
    "bench_crash.py": """
        import os, signal

        def main():
            os.kill(os.getpid(), signal.SIGSEGV)
    """,
    "bench_nomain.py": "VALUE = 1\n",
    "bench_list.py": "def main():\n    return [1, 2]\n",
    "bench_hang.py": """
        import subprocess, sys, time
        from pathlib import Path

        def main():
            child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)"])
            Path(__import__("os").environ["FAKEBENCH_PIDFILE"]).write_text(str(child.pid))
            time.sleep(300)
    """,
}


@pytest.fixture(scope="module")
def fake_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("fakes")
    package = root / PACKAGE
    package.mkdir()
    for name, text in FAKES.items():
        (package / name).write_text(textwrap.dedent(text))
    return root


@pytest.fixture
def env(fake_root, tmp_path, monkeypatch):
    path = os.pathsep.join([str(fake_root), str(REPO), os.environ.get("PYTHONPATH", "")])
    monkeypatch.setenv("PYTHONPATH", path)
    monkeypatch.setenv("FAKEBENCH_PIDFILE", str(tmp_path / "grandchild.pid"))
    monkeypatch.syspath_prepend(str(fake_root))
    return dict(os.environ)


def run_cli(env, *args, timeout_s=120):
    return subprocess.run([sys.executable, "-m", "benchmarks", "--package", PACKAGE, *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout_s)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie waiting for its reaper is gone for our purposes
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except OSError:
        return True


def test_discovery_finds_only_bench_modules(env):
    assert discover(PACKAGE) == sorted(n.removesuffix(".py") for n in FAKES if n.startswith("bench_"))
    assert "bench_gaze_intersection" in discover()


def test_every_benchmark_runs_and_each_failure_is_isolated_and_reported(env, tmp_path):
    out = tmp_path / "run.json"
    done = run_cli(env, "--json", str(out), "--timeout", "4")
    assert done.returncode == 1, done.stdout + done.stderr  # failures, not timings, make it non-zero
    doc = json.loads(out.read_text())
    assert set(doc) == {"format", "date_utc", "quick", "command", "machine", "benchmarks", "load_average_after"}
    assert doc["format"] == 1 and doc["quick"] is False and doc["command"][:2] == ["--package", PACKAGE]
    runs = doc["benchmarks"]
    assert list(runs) == discover(PACKAGE)  # every one, in order, though some failed before others ran
    status = {name: run["status"] for name, run in runs.items()}
    assert status == {"bench_crash": "failed", "bench_fail": "failed", "bench_hang": "timeout", "bench_kw": "ok",
                      "bench_list": "failed", "bench_nomain": "failed", "bench_ok": "ok"}
    assert runs["bench_ok"]["result"] == {"n": 1, "values": [0], "ratio": 2.5, "bad": None, "pair": [1, 2]}
    assert runs["bench_kw"]["result"] == {"runs": 5} and runs["bench_kw"]["args"] == []
    assert runs["bench_fail"]["error"] == "ValueError: boom" and runs["bench_fail"]["result"] is None
    assert "exit code -11" in runs["bench_crash"]["error"]
    assert "no main()" in runs["bench_nomain"]["error"]
    assert "returned list, not a dict" in runs["bench_list"]["error"]
    assert "killed" in runs["bench_hang"]["error"]
    for run in runs.values():
        assert set(run) <= {"status", "seconds", "args", "result", "error"} and run["seconds"] >= 0
    json.dumps(doc, allow_nan=False)  # strict JSON: no NaN or Infinity anywhere
    # the sections were printed, framed, each module's own output inside its frame
    text = done.stdout
    assert text.index("=== bench_ok") < text.index("ok section output") < text.index("--- bench_ok: ok")
    assert "Traceback" in done.stderr and "ValueError: boom" in done.stderr
    assert "=== summary" in text and "results written to" in text


def test_a_timed_out_benchmark_takes_the_processes_it_started_with_it(env, tmp_path):
    done = run_cli(env, "--only", "hang", "--timeout", "3")
    assert done.returncode == 1 and "--- bench_hang: timeout" in done.stdout
    pid = int((tmp_path / "grandchild.pid").read_text())
    deadline = time.monotonic() + 5
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive(pid)


def test_only_selects_with_or_without_prefix_and_a_missing_name_does_not_stop_the_rest(env, tmp_path):
    out = tmp_path / "only.json"
    done = run_cli(env, "--only", "ok", "bench_kw", "--json", str(out))
    assert done.returncode == 0, done.stdout + done.stderr
    assert list(json.loads(out.read_text())["benchmarks"]) == ["bench_ok", "bench_kw"]
    done = run_cli(env, "--only", "no_such", "ok", "--json", str(out))
    runs = json.loads(out.read_text())["benchmarks"]
    assert done.returncode == 1 and runs["bench_ok"]["status"] == "ok"
    assert runs["bench_no_such"]["status"] == "missing" and "bench_ok" in runs["bench_no_such"]["error"]


def test_quick_runs_only_its_set_with_its_command_lines_and_keywords(env):
    out = io.StringIO()
    runs = run_benchmarks(["ok", "kw", "fail"], package=PACKAGE, quick=True,
                          quick_args={"bench_ok": ["--n", "3"], "bench_kw": {"runs": 2}}, out=out)
    by_name = {run.name: run for run in runs}
    assert by_name["bench_ok"].result["values"] == [0, 1, 2] and by_name["bench_ok"].args == ["--n", "3"]
    assert by_name["bench_kw"].result == {"runs": 2}
    assert by_name["bench_fail"].status == "skipped" and by_name["bench_fail"].result is None
    bad = run_benchmarks(["ok"], package=PACKAGE, quick=True, quick_args={"bench_ok": ["--no-such-option"]}, out=out)
    assert bad[0].status == "failed" and "exited with 2" in bad[0].error


def test_quick_set_names_only_existing_benchmarks():
    assert set(QUICK) <= set(discover())
    assert all(isinstance(args, (list, dict)) for args in QUICK.values())


def test_list_prints_every_benchmark_with_its_quick_arguments(env):
    done = run_cli(env, "--list")
    assert done.returncode == 0
    assert [line.split()[0] for line in done.stdout.splitlines()] == discover(PACKAGE)
    assert all("not in the quick set" in line for line in done.stdout.splitlines())


def test_jsonable_unpacks_numpy_and_drops_non_finite_numbers():
    value = {1: np.float32(1.5), "a": np.array([[1, 2]]), "t": (np.int64(3), math.inf), "p": Path("x/y"),
             "nested": [{"n": -math.nan}], "b": np.bool_(True), "o": object}
    out = jsonable(value)
    assert out == {"1": 1.5, "a": [[1, 2]], "t": [3, None], "p": "x/y", "nested": [{"n": None}], "b": True,
                   "o": repr(object)}
    json.dumps(out, allow_nan=False)


def test_machine_info_names_what_a_number_depends_on():
    info = machine_info()
    assert info["logical_cpus"] >= 1 and 1 <= info["usable_cpus"] <= info["logical_cpus"]
    assert info["python"].count(".") == 2
    assert info["packages"]["numpy"] == np.__version__
    assert set(info["packages"]) >= {"opencv-python-headless", "eclipse-zenoh", "msgpack"}
    assert info["git_commit"] is None or len(info["git_commit"]) == 40
    json.dumps(info, allow_nan=False)
