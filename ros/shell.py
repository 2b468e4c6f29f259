"""The ROS shell: stackcause's services and actions for ROS 2, served over rmw_zenoh, no ROS installed.

A role beside the coordinator, not inside it: it speaks rmw_zenoh to ROS clients (key expressions,
liveliness tokens, attachments, CDR through :mod:`.interfaces`) and the query API to the coordinator, over
Zenoh, through :class:`stackcause.Client` like any other client. So the coordinator and its API are
unchanged, the shell can run in the coordinator's process (``stackcause serve --ros``) or on another
machine (``stackcause ros --connect``), and everything the API checks is checked once, in one place.

One ROS node (``stackcause`` by default) with, under its private names (``/<namespace>/<node>/...``):

- services ``stability`` (stackcause_interfaces/srv/Stability) and ``status`` (Status);
- actions ``place`` (Place) and ``explain`` (Explain), each the five entities rcl_action makes: the services
  ``_action/send_goal``, ``_action/get_result``, ``_action/cancel_goal`` (action_msgs/srv/CancelGoal) and
  the topics ``_action/feedback`` and ``_action/status`` (action_msgs/msg/GoalStatusArray, transient local).

Feedback is the query's progress (rollouts done of planned); cancelling a goal cancels its query on the
farm (the API's ``cancel``). Every request gets a typed answer: a response with ``success`` false and the
API's error (the field renamed to the ROS request's), never silence. A ROS client that uses our names with
another type or hash gets a Zenoh error reply saying so, and the shell logs it.

Threads: Zenoh callbacks only decode and hand work to a bounded pool; queries to the coordinator block a
pool thread each. Goal state lives in :class:`GoalTable` under one lock.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

from stackcause.errors import Busy, MalformedPayload, QueryCancelled, StackcauseError

from . import convert, rmw
from .frames import Frames
from .interfaces import CANCEL_GOAL, Interfaces, load_interfaces

log = logging.getLogger("stackcause.ros")

GOAL_STATUS_ARRAY = "action_msgs/msg/GoalStatusArray"
UNKNOWN, ACCEPTED, EXECUTING, CANCELING, SUCCEEDED, CANCELED, ABORTED = range(7)
TERMINAL = {SUCCEEDED, CANCELED, ABORTED}
CANCEL_NONE, CANCEL_REJECTED, CANCEL_UNKNOWN_GOAL, CANCEL_TERMINATED = range(4)


@dataclass(frozen=True)
class RosConfig:
    """Where the node lives in the ROS graph and what it accepts."""

    domain_id: int = 0
    node_name: str = "stackcause"
    namespace: str = "/"
    frames: Frames = field(default_factory=Frames)
    max_goals: int = 16            # goals running at once; more are rejected
    max_requests: int = 64         # service requests waiting or running at once; more get a busy error
    result_keep_s: float = 900.0   # how long a finished goal's result stays available (rcl_action's default)
    timeout_s: float = 600.0       # the longest a query may run on the coordinator


@dataclass
class _Endpoint:
    """One rmw_zenoh service we serve: its key, token and handler."""

    name: str          # fully qualified ROS name
    ros_type: str      # the service type, e.g. stackcause_interfaces/srv/Stability
    request_type: str
    response_type: str
    handler: Callable[[Any, "rmw.Attachment", Any], None]
    key: str = ""


@dataclass
class _Goal:
    goal_id: bytes
    action: "_Action"
    stamp: Any
    client_id: str
    form: str
    status: int = ACCEPTED
    result: Any = None
    finished_at: float | None = None
    waiters: list[tuple[Any, rmw.Attachment]] = field(default_factory=list)


@dataclass
class _Action:
    name: str          # fully qualified, e.g. /stackcause/place
    ros_type: str      # stackcause_interfaces/action/Place
    api_name: str      # placement
    to_request: Callable[[Any, Frames], tuple[dict[str, Any], Any]]
    to_result: Callable[[Interfaces, dict[str, Any], Any, Any], Any]
    feedback_key: str = ""
    status_key: str = ""
    feedback_publisher: Any = None
    status_publisher: Any = None
    sequence: int = 0


class RosShell:
    """Serve stackcause_interfaces over rmw_zenoh on ``session`` until :meth:`close`.

    ``client`` is a :class:`stackcause.Client` of the coordinator (default: one on the same session)."""

    def __init__(self, session: Any, config: RosConfig | None = None, client: Any = None):
        from stackcause.client import Client

        self.session = session
        self.config = config or RosConfig()
        self.client = client or Client(session=session, timeout_s=self.config.timeout_s)
        self.itf = load_interfaces()
        self._zid = str(session.info.zid())
        self.node = rmw.Node(self.config.domain_id, self._zid, 0, self.config.node_name, self.config.namespace)
        self._base = rmw.fully_qualified(self.config.namespace, self.config.node_name)
        self._declared: list[Any] = []
        self._endpoints: dict[str, _Endpoint] = {}
        self._actions: dict[str, _Action] = {}
        self._goals: dict[bytes, _Goal] = {}
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=self.config.max_goals + 8, thread_name_prefix="stackcause-ros")
        self._pending = threading.BoundedSemaphore(self.config.max_requests)
        self._entity_ids = iter(range(1, 1 << 30))
        self._warned: set[str] = set()
        self._closed = False

    # -- lifecycle -------------------------------------------------------------------------------

    def start(self) -> "RosShell":
        import zenoh
        import zenoh.ext

        self._zenoh = zenoh
        liveliness = self.session.liveliness()
        self._declared.append(liveliness.declare_token(self.node.token()))
        self._service("stability", "stackcause_interfaces/srv/Stability", self._on_stability)
        self._service("status", "stackcause_interfaces/srv/Status", self._on_status)
        self._action("place", "stackcause_interfaces/action/Place", "placement",
                     convert.placement_request, convert.placement_result)
        self._action("explain", "stackcause_interfaces/action/Explain", "explain",
                     lambda goal, frames: (convert.explain_request(goal, frames), None),
                     lambda itf, answer, transform, frame: convert.explain_result(itf, answer))
        self._declared.append(liveliness.declare_subscriber(f"{rmw.ADMIN_SPACE}/{self.config.domain_id}/**",
                                                            self._on_graph, history=True))
        log.info("ROS node %s serving %s", self._base, ", ".join(sorted(self._endpoints)))
        return self

    def close(self) -> None:
        self._closed = True
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:
                pass
        self._declared.clear()
        with self._lock:
            running = [g for g in self._goals.values() if g.status not in TERMINAL]
        # Nobody will hear the rest: stop the farm's work for them (on threads of their own, not the pool's,
        # which the running goals occupy), so the goals end and the pool can be joined.
        cancels = [threading.Thread(target=self.client.cancel, args=(g.client_id,), daemon=True) for g in running]
        for thread in cancels:
            thread.start()
        for thread in cancels:
            thread.join(timeout=5.0)
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> "RosShell":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def node_fq_name(self) -> str:
        """The node's fully qualified name, e.g. ``/stackcause``; its services are under it."""
        return self._base

    @property
    def endpoints(self) -> dict[str, str]:
        """Fully qualified ROS service name -> its rmw_zenoh key expression."""
        return {name: e.key for name, e in self._endpoints.items()}

    # -- declarations ----------------------------------------------------------------------------

    def _service(self, name: str, ros_type: str, handler: Callable[..., None], *,
                 request_type: str | None = None, response_type: str | None = None) -> _Endpoint:
        fq = name if name.startswith("/") else f"{self._base}/{name}"
        type_hash = self.itf.hash(ros_type)
        endpoint = _Endpoint(fq, ros_type, request_type or f"{ros_type}_Request",
                             response_type or f"{ros_type}_Response", handler,
                             rmw.data_key(self.config.domain_id, fq, ros_type, type_hash))
        self._endpoints[fq] = endpoint
        self._declared.append(self.session.declare_queryable(
            endpoint.key, lambda query, e=endpoint: self._on_request(e, query), complete=True))
        # Same name, any other type or hash: answered with an error reply that says what we serve.
        wildcard = f"{self.config.domain_id}/{fq.strip('/')}/*/*"
        self._declared.append(self.session.declare_queryable(
            wildcard, lambda query, e=endpoint: self._on_mismatch(e, query), complete=True))
        token = self.node.entity_token(next(self._entity_ids), rmw.SERVICE, fq, ros_type, type_hash, rmw.SERVICE_QOS)
        self._declared.append(self.session.liveliness().declare_token(token))
        return endpoint

    def _action(self, name: str, ros_type: str, api_name: str, to_request: Callable[..., Any],
                to_result: Callable[..., Any]) -> None:
        import zenoh.ext

        fq = f"{self._base}/{name}"
        action = _Action(fq, ros_type, api_name, to_request, to_result)
        self._actions[fq] = action
        base = f"{fq}/_action"
        self._service(f"{base}/send_goal", f"{ros_type}_SendGoal", lambda q, a, m: self._on_send_goal(action, q, a, m))
        self._service(f"{base}/get_result", f"{ros_type}_GetResult",
                      lambda q, a, m: self._on_get_result(action, q, a, m))
        self._service(f"{base}/cancel_goal", CANCEL_GOAL, lambda q, a, m: self._on_cancel(action, q, a, m))
        feedback_type, feedback_hash = f"{ros_type}_FeedbackMessage", self.itf.hash(f"{ros_type}_FeedbackMessage")
        action.feedback_key = rmw.data_key(self.config.domain_id, f"{base}/feedback", feedback_type, feedback_hash)
        action.feedback_publisher = self.session.declare_publisher(action.feedback_key)
        self._declared.append(action.feedback_publisher)
        self._declared.append(self.session.liveliness().declare_token(self.node.entity_token(
            next(self._entity_ids), rmw.PUBLISHER, f"{base}/feedback", feedback_type, feedback_hash, rmw.TOPIC_QOS)))
        status_hash = self.itf.hash(GOAL_STATUS_ARRAY)
        action.status_key = rmw.data_key(self.config.domain_id, f"{base}/status", GOAL_STATUS_ARRAY, status_hash)
        # Transient local, as rmw_zenoh does it: an advanced publisher whose cache late subscribers query.
        # Sequence numbers (miss detection) rather than timestamps order the cache, so the session needs no
        # timestamping: the coordinator's session configuration stays as it is.
        action.status_publisher = zenoh.ext.declare_advanced_publisher(
            self.session, action.status_key, cache=zenoh.ext.CacheConfig(max_samples=1),
            sample_miss_detection=zenoh.ext.MissDetectionConfig(), publisher_detection=True)
        self._declared.append(action.status_publisher)
        self._declared.append(self.session.liveliness().declare_token(self.node.entity_token(
            next(self._entity_ids), rmw.PUBLISHER, f"{base}/status", GOAL_STATUS_ARRAY, status_hash,
            rmw.ACTION_STATUS_QOS)))
        self._publish_status(action)

    # -- Zenoh callbacks (never block) -----------------------------------------------------------

    def _on_request(self, endpoint: _Endpoint, query: Any) -> None:
        raw = query.attachment.to_bytes() if query.attachment is not None else None
        try:
            attachment = rmw.parse_attachment(raw)
        except rmw.AttachmentError as exc:
            self._reply_err(query, f"{endpoint.name}: {exc}")
            return
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            message = self.itf.deserialize(payload, endpoint.request_type)
        except Exception as exc:  # rosbags raises whatever the bytes provoke; all of it means "not this type"
            error = MalformedPayload(f"not a CDR {endpoint.request_type} ({len(payload)} bytes): "
                                     f"{type(exc).__name__}: {exc}", field="request")
            self._reply(query, attachment, self._refusal(endpoint, error), endpoint.response_type)
            return
        if not self._pending.acquire(blocking=False):
            error = Busy(f"the ROS shell has {self.config.max_requests} requests in hand; retry later")
            self._reply(query, attachment, self._refusal(endpoint, error), endpoint.response_type)
            return

        def run() -> None:
            try:
                endpoint.handler(query, attachment, message)
            except Exception as exc:  # a bug here must still answer the client
                log.exception("ROS request on %s failed", endpoint.name)
                self._reply(query, attachment, self._refusal(endpoint, StackcauseError(
                    f"internal error: {type(exc).__name__}: {exc}")), endpoint.response_type)
            finally:
                self._pending.release()

        try:
            self._pool.submit(run)
        except RuntimeError:  # shutting down
            self._pending.release()

    def _on_mismatch(self, endpoint: _Endpoint, query: Any) -> None:
        key = str(query.key_expr)
        if key == endpoint.key:
            return  # ours: the exact queryable answers it
        parts = key.split("/")
        their_type, their_hash = rmw.ros_type_name(parts[-2]) or parts[-2], parts[-1]
        message = (f"{endpoint.name} is served as {endpoint.ros_type} with type hash "
                   f"{self.itf.hash(endpoint.ros_type)}; this request is for {their_type} with {their_hash}. "
                   f"Build stackcause_interfaces from the stackcause version the farm runs (docs/ros2.md).")
        self._warn_once(f"call:{key}", "ROS client called %s", message)
        self._reply_err(query, message)

    def _on_graph(self, sample: Any) -> None:
        if sample.kind != self._zenoh.SampleKind.PUT:
            return
        token = rmw.parse_token(str(sample.key_expr))
        if token is None or token.name is None or token.zid == self._zid:
            return
        endpoint = self._endpoints.get(token.name)
        expected: tuple[str, str] | None = None
        if endpoint is not None and token.kind == rmw.CLIENT:
            expected = (endpoint.ros_type, self.itf.hash(endpoint.ros_type))
        elif token.kind == rmw.SUBSCRIPTION:
            for action in self._actions.values():
                if token.name == f"{action.name}/_action/feedback":
                    expected = (f"{action.ros_type}_FeedbackMessage", self.itf.hash(f"{action.ros_type}_FeedbackMessage"))
                elif token.name == f"{action.name}/_action/status":
                    expected = (GOAL_STATUS_ARRAY, self.itf.hash(GOAL_STATUS_ARRAY))
        if expected is None:
            return
        their_type = rmw.ros_type_name(token.dds_type or "") or token.dds_type
        if (their_type, token.type_hash) != expected:
            self._warn_once(f"graph:{sample.key_expr}", "%s", (
                f"ROS node {token.namespace.rstrip('/')}/{token.node} uses {token.name} with {their_type} "
                f"{token.type_hash}; this server has {expected[0]} {expected[1]}: its calls cannot reach us "
                f"(rebuild its stackcause_interfaces from this stackcause version)"))

    def _warn_once(self, key: str, fmt: str, *args: Any) -> None:
        with self._lock:
            if key in self._warned:
                return
            self._warned.add(key)
        log.warning(fmt, *args)

    # -- services ----------------------------------------------------------------------------------

    def _on_stability(self, query: Any, attachment: rmw.Attachment, request: Any) -> None:
        endpoint = self._endpoints[f"{self._base}/stability"]
        try:
            answer = self.client.query("stability", convert.stability_request(request, self.config.frames))
            response = convert.stability_response(self.itf, answer)
        except StackcauseError as exc:
            response = self._refusal(endpoint, exc)
        self._reply(query, attachment, response, endpoint.response_type)

    def _on_status(self, query: Any, attachment: rmw.Attachment, request: Any) -> None:
        endpoint = self._endpoints[f"{self._base}/status"]
        try:
            response = convert.status_response(self.itf, self.client.query("status", {}, timeout_s=10.0))
        except StackcauseError as exc:
            response = self._refusal(endpoint, exc)
        self._reply(query, attachment, response, endpoint.response_type)

    # -- actions -----------------------------------------------------------------------------------

    def _on_send_goal(self, action: _Action, query: Any, attachment: rmw.Attachment, request: Any) -> None:
        response_type = f"{action.ros_type}_SendGoal_Response"
        goal_id = bytes(request.goal_id.uuid)
        stamp = convert.stamp_now(self.itf)
        with self._lock:
            self._expire_goals()
            running = sum(1 for g in self._goals.values() if g.status not in TERMINAL)
            accept = goal_id not in self._goals and running < self.config.max_goals
            if accept:
                goal = _Goal(goal_id, action, stamp, uuid.uuid4().hex, attachment.form)
                self._goals[goal_id] = goal
        if not accept:
            log.warning("goal %s on %s rejected: %s", goal_id.hex(), action.name,
                        "duplicate goal id" if goal_id in self._goals else f"{self.config.max_goals} goals running")
        self._reply(query, attachment, self.itf.new(response_type, accepted=accept, stamp=stamp), response_type)
        if accept:
            self._publish_status(action)
            self._run_goal(goal, request.goal)  # this pool thread carries the goal to its end

    def _run_goal(self, goal: _Goal, ros_goal: Any) -> None:
        action = goal.action
        result_type = f"{action.ros_type}_Result"
        try:
            request, transform = action.to_request(ros_goal, self.config.frames)
            with self._lock:
                if goal.status == ACCEPTED:
                    goal.status = EXECUTING
                cancelled_early = goal.status == CANCELING
            self._publish_status(action)
            if cancelled_early:
                raise QueryCancelled("cancelled by the ROS client before it started")

            def progress(done: int, planned: int) -> None:
                self._publish_feedback(goal, done, planned)

            answer = self.client.query(action.api_name, request, progress=progress, client_id=goal.client_id)
            result, status = action.to_result(self.itf, answer, transform, ros_goal.tower.header.frame_id), SUCCEEDED
        except QueryCancelled as exc:
            result, status = convert.failure(self.itf, result_type, exc), CANCELED
        except StackcauseError as exc:
            result, status = convert.failure(self.itf, result_type, exc), ABORTED
        except Exception as exc:
            log.exception("goal %s on %s failed", goal.goal_id.hex(), action.name)
            result = convert.failure(self.itf, result_type, StackcauseError(f"internal error: {type(exc).__name__}: {exc}"))
            status = ABORTED
        self._finish(goal, status, result)

    def _finish(self, goal: _Goal, status: int, result: Any) -> None:
        with self._lock:
            goal.status, goal.result, goal.finished_at = status, result, time.monotonic()
            waiters, goal.waiters = goal.waiters, []
        for query, attachment in waiters:
            self._reply_result(goal, query, attachment)
        self._publish_status(goal.action)

    def _on_get_result(self, action: _Action, query: Any, attachment: rmw.Attachment, request: Any) -> None:
        goal_id = bytes(request.goal_id.uuid)
        with self._lock:
            goal = self._goals.get(goal_id)
            if goal is not None and goal.action is action and goal.status not in TERMINAL:
                goal.waiters.append((query, attachment))  # answered when the goal ends
                return
        if goal is None or goal.action is not action:
            response_type = f"{action.ros_type}_GetResult_Response"
            self._reply(query, attachment, self.itf.new(response_type, status=UNKNOWN), response_type)
            return
        self._reply_result(goal, query, attachment)

    def _reply_result(self, goal: _Goal, query: Any, attachment: rmw.Attachment) -> None:
        response_type = f"{goal.action.ros_type}_GetResult_Response"
        self._reply(query, attachment, self.itf.new(response_type, status=goal.status, result=goal.result),
                    response_type)

    def _on_cancel(self, action: _Action, query: Any, attachment: rmw.Attachment, request: Any) -> None:
        """rcl_action's rules: a zero goal id with a zero stamp cancels every goal; a stamp, every goal
        accepted at or before it; a goal id, that goal (and, with a stamp, those before it too)."""
        info = request.goal_info
        goal_id = bytes(info.goal_id.uuid)
        before = (int(info.stamp.sec), int(info.stamp.nanosec))
        everything = not any(goal_id) and before == (0, 0)
        with self._lock:
            candidates = [g for g in self._goals.values() if g.action is action and (
                everything or g.goal_id == goal_id
                or (before != (0, 0) and (int(g.stamp.sec), int(g.stamp.nanosec)) <= before))]
            cancelling = [g for g in candidates if g.status in (ACCEPTED, EXECUTING)]
            for g in cancelling:
                g.status = CANCELING
        if cancelling:
            code = CANCEL_NONE
        elif any(goal_id) and not candidates:
            code = CANCEL_UNKNOWN_GOAL
        elif candidates and all(g.status in TERMINAL for g in candidates):
            code = CANCEL_TERMINATED
        else:
            code = CANCEL_NONE  # nothing to cancel is an answer (rcl_action: empty goals_canceling)
        infos = [self.itf.new("action_msgs/msg/GoalInfo",
                              goal_id=self.itf.new("unique_identifier_msgs/msg/UUID", uuid=_uuid_array(g.goal_id)),
                              stamp=g.stamp) for g in cancelling]
        response_type = f"{CANCEL_GOAL}_Response"
        self._reply(query, attachment, self.itf.new(response_type, return_code=code, goals_canceling=infos),
                    response_type)
        if cancelling:
            self._publish_status(action)
        for g in cancelling:
            self._cancel_on_farm(g)

    def _cancel_on_farm(self, goal: _Goal) -> None:
        """The API's cancel, retried while the query may not have reached the coordinator yet."""
        for _ in range(25):
            with self._lock:
                if goal.status in TERMINAL:
                    return
            if self.client.cancel(goal.client_id):
                return
            time.sleep(0.2)
        log.warning("goal %s: the coordinator knew no query to cancel", goal.goal_id.hex())

    def _expire_goals(self) -> None:
        now = time.monotonic()
        for goal_id in [g.goal_id for g in self._goals.values()
                        if g.finished_at is not None and now - g.finished_at > self.config.result_keep_s]:
            del self._goals[goal_id]

    # -- topics --------------------------------------------------------------------------------------

    def _next_attachment(self, action: _Action, form: str, key: str) -> bytes:
        with self._lock:
            action.sequence += 1
            seq = action.sequence
        return rmw.Attachment(seq, time.time_ns(), rmw.gid_of(key), form).to_bytes()

    def _publish_feedback(self, goal: _Goal, done: int, planned: int) -> None:
        action = goal.action
        message = self.itf.new(f"{action.ros_type}_FeedbackMessage",
                               goal_id=self.itf.new("unique_identifier_msgs/msg/UUID", uuid=_uuid_array(goal.goal_id)),
                               feedback=self.itf.new(f"{action.ros_type}_Feedback", rollouts_done=int(done),
                                                     rollouts_planned=int(planned)))
        try:
            action.feedback_publisher.put(self.itf.serialize(message, f"{action.ros_type}_FeedbackMessage"),
                                          attachment=self._next_attachment(action, goal.form, action.feedback_key))
        except Exception:
            log.warning("could not publish feedback on %s", action.feedback_key)

    def _publish_status(self, action: _Action) -> None:
        with self._lock:
            goals = [g for g in self._goals.values() if g.action is action]
            form = goals[-1].form if goals else rmw.COMPACT
            statuses = [self.itf.new("action_msgs/msg/GoalStatus", status=g.status, goal_info=self.itf.new(
                "action_msgs/msg/GoalInfo",
                goal_id=self.itf.new("unique_identifier_msgs/msg/UUID", uuid=_uuid_array(g.goal_id)), stamp=g.stamp))
                for g in goals]
        message = self.itf.new(GOAL_STATUS_ARRAY, status_list=statuses)
        try:
            action.status_publisher.put(self.itf.serialize(message, GOAL_STATUS_ARRAY),
                                        attachment=self._next_attachment(action, form, action.status_key))
        except Exception:
            log.warning("could not publish status on %s", action.status_key)

    # -- replies -------------------------------------------------------------------------------------

    def _refusal(self, endpoint: _Endpoint, error: StackcauseError) -> Any:
        """The typed answer to a request that cannot be served, for each kind of endpoint."""
        rtype = endpoint.response_type
        if rtype.endswith("_SendGoal_Response"):
            return self.itf.new(rtype, accepted=False, stamp=convert.stamp_now(self.itf))
        if rtype.endswith("_GetResult_Response"):
            return self.itf.new(rtype, status=UNKNOWN)
        if rtype == f"{CANCEL_GOAL}_Response":
            return self.itf.new(rtype, return_code=CANCEL_REJECTED)
        return convert.failure(self.itf, rtype, error)

    def _reply(self, query: Any, attachment: rmw.Attachment, message: Any, type_name: str) -> None:
        try:
            payload = self.itf.serialize(message, type_name)
            query.reply(query.key_expr, payload, encoding=self._zenoh.Encoding("application/cdr"),
                        attachment=attachment.reply(time.time_ns()).to_bytes())
        except Exception:
            log.exception("could not reply on %s", query.key_expr)
        finally:
            _drop(query)

    def _reply_err(self, query: Any, message: str) -> None:
        try:
            query.reply_err(message.encode(), encoding=self._zenoh.Encoding.TEXT_PLAIN)
        except Exception:
            log.warning("could not send an error reply on %s", query.key_expr)
        finally:
            _drop(query)


def _uuid_array(goal_id: bytes) -> Any:
    import numpy as np

    return np.frombuffer(goal_id, dtype=np.uint8).copy()


def _drop(query: Any) -> None:
    try:
        query.drop()
    except Exception:
        pass
