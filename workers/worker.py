"""A worker: a pure evaluator of the physics mechanism T, behind Zenoh.

Its id is ``<name>/<pid>-<zid>``: the machine's name (in deploy/ the name its
credential is confined to by the router's access control) and the Zenoh session
it runs on. It declares, in this order, a queryable for rollout jobs on
``stackcause/workers/<id>/jobs``, a subscriber for cancellations on
``stackcause/workers/<id>/cancel``, and then its liveliness token
``stackcause/workers/<id>/<backend>/<capacity>``, so the coordinator never sees
a worker that cannot take jobs yet. The coordinator counts a job's reply only
if it comes from the session the id names. Jobs carry concrete initial states;
the worker never samples noise.

Each of the ``threads`` executor threads owns its own backend instance (engine
state is not shared between threads). The id is fresh per process
incarnation, so a worker that was frozen and comes back is a new worker and its
late results are recognised as duplicates by job id.
"""

from __future__ import annotations

import collections
import logging
import os
import queue
import re
import socket
import threading
import time
from typing import Any

from stackcause import protocol
from stackcause.backends import create_backend
from stackcause.errors import BackendError, InvalidInput, SimulationFailed, StackcauseError

log = logging.getLogger("stackcause.worker")


def default_name() -> str:
    """This machine's host name as a worker name (one plain key chunk)."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:48] or "host"


class Worker:
    def __init__(
        self,
        session: Any,
        backend: str,
        threads: int = 1,
        backend_options: dict[str, Any] | None = None,
        name: str | None = None,
    ):
        if threads < 1:
            raise ValueError("threads must be at least 1")
        name = name or default_name()
        if not protocol.valid_name(name):
            raise InvalidInput(f"a worker name is 1..64 of A-Z a-z 0-9 _ . - (one key chunk), got {name!r}", field="name")
        self.session = session
        self.backend_name = backend
        self.threads = threads
        self.name = name
        self.worker_id = protocol.worker_id_for(name, os.getpid(), str(session.zid()))
        # Fail at start-up, not on the first job, if the backend cannot run here.
        self._backends = [create_backend(backend, **(backend_options or {})) for _ in range(threads)]
        self._jobs: queue.Queue[Any] = queue.Queue()
        self._cancelled: collections.OrderedDict[str, None] = collections.OrderedDict()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._declared: list[Any] = []
        self._executors: list[threading.Thread] = []
        self.jobs_done = 0
        self.rollouts_done = 0

    def start(self) -> "Worker":
        self._declared.append(self.session.declare_queryable(protocol.worker_jobs_key(self.worker_id), self._jobs.put))
        self._declared.append(self.session.declare_subscriber(protocol.worker_cancel_key(self.worker_id), self._on_cancel))
        for k, backend in enumerate(self._backends):
            t = threading.Thread(target=self._execute, args=(backend,), name=f"stackcause-worker-{k}", daemon=True)
            t.start()
            self._executors.append(t)
        token_key = protocol.worker_token_key(self.worker_id, self.backend_name, self.threads)
        self._declared.append(self.session.liveliness().declare_token(token_key))
        log.info("worker %s serving backend %s with %d thread(s)", self.worker_id, self.backend_name, self.threads)
        return self

    def close(self) -> None:
        self._stop.set()
        for _ in self._executors:
            self._jobs.put(None)
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:
                pass
        self._declared.clear()
        for t in self._executors:
            t.join(timeout=10)
        while True:
            try:
                q = self._jobs.get_nowait()
            except queue.Empty:
                break
            if q is not None:
                _drop(q)
        for backend in self._backends:
            backend.close()

    def __enter__(self) -> "Worker":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_cancel(self, sample: Any) -> None:
        try:
            job_ids = protocol.decode_message(sample.payload.to_bytes())
        except Exception:
            return
        if not isinstance(job_ids, list):
            return
        with self._lock:
            for job_id in job_ids:
                self._cancelled[str(job_id)] = None
            while len(self._cancelled) > 10_000:
                self._cancelled.popitem(last=False)

    def _execute(self, backend: Any) -> None:
        while not self._stop.is_set():
            query = self._jobs.get()
            if query is None:
                return
            try:
                self._run_job(backend, query)
            except Exception:
                log.exception("job failed unexpectedly")
            finally:
                _drop(query)

    def _run_job(self, backend: Any, query: Any) -> None:
        try:
            job = protocol.decode_job(query.payload.to_bytes())
        except Exception as exc:
            query.reply_err(protocol.encode_message({"code": "malformed_job", "message": f"{type(exc).__name__}: {exc}"}))
            return
        with self._lock:
            if job.job_id in self._cancelled:
                return  # finished without a reply; the coordinator no longer needs it
        if job.backend != self.backend_name:
            err = BackendError(f"worker {self.worker_id} runs {self.backend_name!r}, not {job.backend!r}")
            query.reply_err(protocol.encode_message(err.to_wire()))
            return
        t0 = time.perf_counter()
        try:
            if job.parameters is not None:
                outcomes = backend.simulate(job.scene, job.poses, job.settings, job.parameters)
            else:
                outcomes = backend.simulate(job.scene, job.poses, job.settings)
        except StackcauseError as exc:
            query.reply_err(protocol.encode_message(exc.to_wire()))
            return
        except Exception as exc:
            err = SimulationFailed(f"{self.backend_name} raised {type(exc).__name__}: {exc}")
            query.reply_err(protocol.encode_message(err.to_wire()))
            return
        elapsed = time.perf_counter() - t0
        query.reply(query.key_expr, protocol.encode_result(job.job_id, self.worker_id, outcomes, elapsed))
        with self._lock:
            self.jobs_done += 1
            self.rollouts_done += len(outcomes)


def _drop(query: Any) -> None:
    try:
        query.drop()
    except Exception:
        pass
