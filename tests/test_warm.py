"""The warm local farm, with real processes: started by the first command, found by the next, the same answers
as a cold farm, ending itself after its idle time, and refusing a directory other users could reach."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from stackcause.errors import FarmError

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parent.parent


def run(args, env, timeout=180):
    return subprocess.run([str(BIN / "stackcause"), *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)


def ready_files(directory: Path):
    return sorted(directory.glob("*.ready"))


def _kill_farms(directory: Path) -> None:
    for ready in ready_files(directory):
        try:
            pid = json.loads(ready.read_text())["pid"]
            os.kill(pid, signal.SIGTERM)
        except (OSError, ValueError, KeyError):
            pass


def test_a_warm_farm_is_started_once_reused_answers_like_a_cold_one_and_ends_itself():
    runtime = Path(tempfile.mkdtemp(prefix="sc-warm-"))  # short: a unix socket path has at most ~100 bytes
    env = {**os.environ, "XDG_RUNTIME_DIR": str(runtime), "STACKCAUSE_WARM_FARM": "1", "STACKCAUSE_WARM_IDLE_S": "4"}
    directory = runtime / "stackcause"
    args = ["predict", "examples/tower5.json", "--samples", "120", "--sensor-sigma", "0.004", "--seed", "3",
            "--workers", "2", "--json"]
    try:
        first = run(args, env)
        assert first.returncode == 0, first.stderr
        (ready,) = ready_files(directory)
        farm = json.loads(ready.read_text())
        assert farm["endpoint"].startswith("unixsock-stream/") and str(directory) in farm["endpoint"]
        assert oct(directory.stat().st_mode & 0o777) == "0o700"
        second = run(args, env)
        assert second.returncode == 0, second.stderr
        assert [json.loads(r.read_text())["pid"] for r in ready_files(directory)] == [farm["pid"]]  # the same farm
        cold = run([*args, "--cold"], env)
        assert cold.returncode == 0, cold.stderr
        answers = [json.loads(p.stdout) for p in (first, second, cold)]
        for a in answers:
            for volatile in ("query_id", "elapsed_s", "repeated"):
                a.pop(volatile, None)
        assert answers[0] == answers[1] == answers[2]
        # unused for its idle time, it ends itself: the server and its workers exit, its files go
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and _alive(farm["pid"]):
            time.sleep(0.2)
        assert not _alive(farm["pid"])
        assert ready_files(directory) == []
        assert not list(directory.glob("*.users"))
        workers = subprocess.run(["pgrep", "-f", f"--parent-pid {farm['pid']}"], capture_output=True, text=True)
        assert workers.stdout.strip() == ""
        # and the next command starts a new one
        third = run(args, env)
        assert third.returncode == 0, third.stderr
        (ready,) = ready_files(directory)
        assert json.loads(ready.read_text())["pid"] != farm["pid"]
    finally:
        _kill_farms(directory)
        shutil.rmtree(runtime, ignore_errors=True)


def test_warm_lists_and_stops_the_farms_of_this_user():
    runtime = Path(tempfile.mkdtemp(prefix="sc-warm-"))
    env = {**os.environ, "XDG_RUNTIME_DIR": str(runtime), "STACKCAUSE_WARM_FARM": "1", "STACKCAUSE_WARM_IDLE_S": "600"}
    directory = runtime / "stackcause"
    try:
        assert "no warm farm is running" in run(["warm"], env).stdout
        first = run(["predict", "examples/tower5.json", "--workers", "1"], env)
        assert first.returncode == 0, first.stderr
        (ready,) = ready_files(directory)
        pid = json.loads(ready.read_text())["pid"]
        listed = run(["warm"], env)
        assert listed.returncode == 0 and f"pid {pid}" in listed.stdout and "mujoco, 1 worker(s)" in listed.stdout
        stopped = run(["warm", "--stop"], env, timeout=60)
        assert stopped.returncode == 0, stopped.stderr
        assert f"stopped: mujoco, 1 worker(s), pid {pid}" in stopped.stdout
        assert not _alive(pid) and ready_files(directory) == []
        workers = subprocess.run(["pgrep", "-f", f"--parent-pid {pid}"], capture_output=True, text=True)
        assert workers.stdout.strip() == ""
        assert "no warm farm is running" in run(["warm", "--stop"], env).stdout
    finally:
        _kill_farms(directory)
        shutil.rmtree(runtime, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (not reaped yet by its parent, pid 1) counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_directory_other_users_can_reach_is_refused(tmp_path, monkeypatch):
    from stackcause.coordinator import warm

    runtime = tmp_path / "run"
    (runtime / "stackcause").mkdir(parents=True)
    os.chmod(runtime / "stackcause", 0o755)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    with pytest.raises(FarmError, match="open to other users"):
        warm.private_directory()
    os.chmod(runtime / "stackcause", 0o700)
    assert warm.private_directory() == runtime / "stackcause"


def test_warm_farm_switches(monkeypatch):
    from stackcause.coordinator import warm

    monkeypatch.setenv("STACKCAUSE_WARM_FARM", "0")
    assert not warm.enabled()
    monkeypatch.setenv("STACKCAUSE_WARM_FARM", "1")
    assert warm.enabled()
    monkeypatch.setenv("STACKCAUSE_WARM_IDLE_S", "soon")
    with pytest.raises(FarmError, match="STACKCAUSE_WARM_IDLE_S"):
        warm.idle_seconds()
