"""The embedded farm: a coordinator and local worker processes, reachable only by their user.

What every query command uses when no ``--connect`` endpoint is given. The
coordinator runs in this process on a Zenoh peer session listening on a unix
socket in a fresh private directory (mode 0700), so only the user who started
the farm (and root) can reach it: no other local user can pose as a worker,
intercept jobs or use the farm. Workers are separate processes (one per core by
default) that connect to it; multicast scouting is off everywhere. Nothing to
configure, no router. Leaving the context ends every process it started and
removes the directory. On a system without unix sockets it falls back to a
loopback TCP port (reachable by every local user).

The workers are the user's own processes, so results are not re-run for
verification unless a config asks for it (``dispatch.verify_fraction``).

Start-up fails fast and says why: the backend is checked in this process first
(an unknown name is ``unknown_backend``, a missing engine ``backend_unavailable``,
before any process starts), and a worker that exits while the farm waits for
it ends the wait at once with the last lines of its own stderr.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import IO, Any, Sequence

from stackcause.errors import FarmError
from stackcause.zenoh_config import free_tcp_endpoint, make_config, private_unix_endpoint

from .dispatch import DispatchConfig
from .service import CoordinatorConfig, CoordinatorService


def default_worker_count() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def worker_command(backend: str, connect: str, threads: int = 1, extra: Sequence[str] = ()) -> list[str]:
    return [sys.executable, "-P", "-m", "stackcause.workers", "--backend", backend, "--connect", connect, "--threads", str(threads),
            "--parent-pid", str(os.getpid()), *extra]


class EmbeddedFarm:
    """``with EmbeddedFarm(workers=2) as farm: Client(farm.endpoint)...``"""

    def __init__(
        self,
        workers: int | None = None,
        backend: str = "mujoco",
        *,
        config: CoordinatorConfig | None = None,
        start_timeout_s: float = 60.0,
        worker_args: Sequence[str] = (),
        quiet: bool = True,
        loopback_tcp: bool = False,
        directory: str | None = None,
        ready_workers: int | None = None,
    ):
        """``loopback_tcp``: listen on a free ``tcp/127.0.0.1`` port instead of the private unix socket, for tools
        that speak TCP only (every local user can then reach the farm). ``directory``: put the socket in this
        directory (made 0700; kept when the farm ends, its socket removed) instead of a fresh one (the warm farm,
        coordinator/warm.py). ``ready_workers``: enter once this many workers have joined (default: all of them);
        the rest join while the first queries run (the answers do not depend on how many workers there are), and a
        worker that exits during start-up still ends the wait with its error while the wait lasts."""
        self.n_workers = default_worker_count() if workers is None else workers
        self.ready_workers = self.n_workers if ready_workers is None else max(1, min(int(ready_workers), self.n_workers))
        self.backend = backend
        self.config = config or CoordinatorConfig(dispatch=DispatchConfig(verify_fraction=0.0))
        self.start_timeout_s = start_timeout_s
        self.worker_args = tuple(worker_args)
        self.quiet = quiet
        self.loopback_tcp = loopback_tcp
        self.directory: str | None = None
        self._given_directory = directory
        self.endpoint = ""  # set on entering: a unix socket in a fresh private directory
        self.session: Any = None
        self.service: CoordinatorService | None = None
        self.processes: list[subprocess.Popen[bytes]] = []
        self._stderr: dict[int, IO[bytes]] = {}  # pid -> the file its stderr goes to (quiet mode)
        self.lost_workers: list[dict[str, Any]] = []  # local workers that exited while the farm was open
        self._closing = threading.Event()
        self._watcher: threading.Thread | None = None

    def __enter__(self) -> "EmbeddedFarm":
        import zenoh

        from stackcause.backends import require_backend

        require_backend(self.backend)  # unknown name or missing engine: say so now, not after a timeout
        try:
            if os.name == "posix" and not self.loopback_tcp:
                self.directory = self._given_directory or tempfile.mkdtemp(prefix="stackcause-farm-")
                self.endpoint = private_unix_endpoint(self.directory)
            else:  # asked for, or no unix sockets
                self.endpoint = free_tcp_endpoint()
            self.session = zenoh.open(make_config(mode="peer", listen=[self.endpoint]))
            self.service = CoordinatorService(self.session, self.config).start()
            for _ in range(self.n_workers):
                self.add_worker()
            self._wait_for_workers()
            self._watcher = threading.Thread(target=self._watch_workers, name="stackcause-farm-watch", daemon=True)
            self._watcher.start()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _watch_workers(self, interval_s: float = 0.2) -> None:
        """Say so when a local worker process ends while the farm is open, joined or not (a farm entered with
        ``ready_workers`` below its count runs while the rest start, and one of them may fail to): a warning on
        stderr with its exit code and the end of its stderr, and an entry in :attr:`lost_workers`. The farm keeps
        serving on the workers it has; answers do not depend on how many there are."""
        reported: set[int] = set()
        while not self._closing.wait(interval_s):
            for proc in list(self.processes):
                code = proc.poll()
                if code is None or proc.pid in reported or self._closing.is_set():
                    continue
                reported.add(proc.pid)
                live = sum(p.poll() is None for p in self.processes)
                self.lost_workers.append({"pid": proc.pid, "exit_code": code, "live_workers": live})
                print(f"stackcause: warning: local worker {proc.pid} exited (exit code {code}); the farm goes on "
                      f"with {live} of {len(self.processes)}" + self._stderr_tail(proc), file=sys.stderr, flush=True)

    def _wait_for_workers(self) -> None:
        """Until ``ready_workers`` (every worker unless asked) have joined; a worker that exits first ends the wait
        with its own error."""
        assert self.service is not None
        deadline = time.monotonic() + self.start_timeout_s
        while not self.service.wait_for_workers(self.ready_workers, self.backend, 0.05):
            dead = [p for p in self.processes if p.poll() is not None]
            if dead:
                raise FarmError(f"a local worker exited during start-up (exit code {dead[0].returncode})"
                                + self._stderr_tail(dead[0]))
            if time.monotonic() >= deadline:
                raise FarmError(f"only {len(self.service.dispatcher.workers)} of {self.n_workers} local workers "
                                f"joined within {self.start_timeout_s:g} s" + self._stderr_tail(self.processes[0]))

    def _stderr_tail(self, proc: subprocess.Popen[bytes], lines: int = 15) -> str:
        file = self._stderr.get(proc.pid)
        if file is None:
            return ""
        file.flush()
        file.seek(0)
        text = file.read().decode("utf-8", "replace").strip().splitlines()[-lines:]
        return ("; its stderr:\n  " + "\n  ".join(text)) if text else "; it wrote nothing to stderr"

    def add_worker(self, backend: str | None = None, threads: int = 1) -> subprocess.Popen[bytes]:
        stderr: Any = None
        if self.quiet:  # kept, so a worker that fails can say why
            stderr = tempfile.TemporaryFile(prefix="stackcause-worker-")
        proc = subprocess.Popen(
            worker_command(backend or self.backend, self.endpoint, threads, self.worker_args),
            stdout=subprocess.DEVNULL if self.quiet else None,
            stderr=stderr,
            start_new_session=True,
        )
        if stderr is not None:
            self._stderr[proc.pid] = stderr
        self.processes.append(proc)
        return proc

    def __exit__(self, *exc: object) -> None:
        self._closing.set()
        if self._watcher is not None:
            self._watcher.join()
            self._watcher = None
        for proc in self.processes:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for proc in self.processes:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.processes.clear()
        for file in self._stderr.values():
            file.close()
        self._stderr.clear()
        if self.service is not None:
            self.service.close()
            self.service = None
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.directory is not None:
            if self._given_directory is None:
                shutil.rmtree(self.directory, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(self.directory, "farm.sock"))
            self.directory = None
