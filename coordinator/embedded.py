"""The embedded farm: a coordinator and local worker processes on loopback.

What every query command uses when no ``--connect`` endpoint is given. The
coordinator runs in this process on a Zenoh peer session listening on a free
loopback port; workers are separate processes (one per core by default) that
connect to it; multicast scouting is off everywhere. Nothing to configure, no
router. Leaving the context ends every process it started.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import Any, Sequence

from stackcause.errors import FarmError
from stackcause.zenoh_config import free_tcp_endpoint, make_config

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
    ):
        self.n_workers = default_worker_count() if workers is None else workers
        self.backend = backend
        self.config = config
        self.start_timeout_s = start_timeout_s
        self.worker_args = tuple(worker_args)
        self.quiet = quiet
        self.endpoint = free_tcp_endpoint()
        self.session: Any = None
        self.service: CoordinatorService | None = None
        self.processes: list[subprocess.Popen[bytes]] = []

    def __enter__(self) -> "EmbeddedFarm":
        import zenoh

        try:
            self.session = zenoh.open(make_config(mode="peer", listen=[self.endpoint]))
            self.service = CoordinatorService(self.session, self.config).start()
            for _ in range(self.n_workers):
                self.add_worker()
            if not self.service.wait_for_workers(self.n_workers, self.backend, self.start_timeout_s):
                dead = [p.args for p in self.processes if p.poll() is not None]
                raise FarmError(
                    f"only {len(self.service.dispatcher.workers)} of {self.n_workers} local workers started"
                    + (f"; exited: {dead}" if dead else "")
                )
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def add_worker(self, backend: str | None = None, threads: int = 1) -> subprocess.Popen[bytes]:
        out = subprocess.DEVNULL if self.quiet else None
        proc = subprocess.Popen(
            worker_command(backend or self.backend, self.endpoint, threads, self.worker_args),
            stdout=out,
            stderr=out,
            start_new_session=True,
        )
        self.processes.append(proc)
        return proc

    def __exit__(self, *exc: object) -> None:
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
        if self.service is not None:
            self.service.close()
            self.service = None
        if self.session is not None:
            self.session.close()
            self.session = None
