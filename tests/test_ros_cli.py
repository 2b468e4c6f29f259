"""stackcause serve --ros and stackcause ros: the ROS shell from the command line, as real processes."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from stackcause.ros import rmw  # noqa: E402
from stackcause.ros.interfaces import load_interfaces  # noqa: E402
from stackcause.zenoh_config import free_tcp_endpoint, make_config  # noqa: E402

pytestmark = [pytest.mark.farm]


def _status_call(session, key):
    itf = load_interfaces()
    payload = itf.serialize(itf.new("stackcause_interfaces/srv/Status_Request"), "stackcause_interfaces/srv/Status_Request")
    attachment = rmw.Attachment(1, time.time_ns(), bytes(16)).to_bytes()
    replies = list(session.get(key, payload=payload, attachment=attachment, timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None
    return itf.deserialize(replies[0].ok.payload.to_bytes(), "stackcause_interfaces/srv/Status_Response")


def _wait_for_token(session, pattern, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        tokens = [str(r.ok.key_expr) for r in session.liveliness().get(pattern, timeout=1.0) if r.ok]
        if tokens:
            return tokens
        time.sleep(0.2)
    return []


def _open(endpoint, timeout_s=30.0):
    import zenoh

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(make_config(mode="client", connect=[endpoint]))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def _stop(proc):
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return None


def test_serve_with_ros_and_a_separate_ros_shell():
    itf = load_interfaces()
    endpoint = free_tcp_endpoint()
    serve = subprocess.Popen([sys.executable, "-m", "stackcause.cli", "serve", "--listen", endpoint, "--ros",
                              "--ros-domain-id", "5", "--ros-frame", "base_link=0.1,0,0"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    shell = None
    try:
        with _open(endpoint) as session:
            assert _wait_for_token(session, "@ros2_lv/5/*/0/0/NN/%/%/stackcause"), "serve --ros announced no node"
            key = rmw.data_key(5, "/stackcause/status", "stackcause_interfaces/srv/Status",
                               itf.hash("stackcause_interfaces/srv/Status"))
            answer = _status_call(session, key)
            assert answer.success and answer.default_backend == "mujoco" and len(answer.workers) == 0
            # the shell on its own, as another process: a client of the same Zenoh network
            shell = subprocess.Popen([sys.executable, "-m", "stackcause.cli", "ros", "--connect", endpoint,
                                      "--ros-domain-id", "6", "--ros-node-name", "shell2", "--ros-namespace", "/lab"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            assert _wait_for_token(session, "@ros2_lv/6/*/0/0/NN/%/%lab/shell2"), "stackcause ros announced no node"
            key = rmw.data_key(6, "/lab/shell2/status", "stackcause_interfaces/srv/Status",
                               itf.hash("stackcause_interfaces/srv/Status"))
            assert _status_call(session, key).success
    finally:
        codes = [_stop(p) for p in (shell, serve) if p is not None]
    assert codes == [0] * len(codes)


def test_a_bad_frame_option_fails_fast():
    run = subprocess.run([sys.executable, "-m", "stackcause.cli", "ros", "--connect", "tcp/127.0.0.1:1",
                          "--ros-frame", "base_link=1,2"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 1 and "NAME=x,y,z" in run.stderr
