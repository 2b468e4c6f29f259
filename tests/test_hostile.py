"""Hostile input and load against a real coordinator and real workers.

- Fuzz: at least 1000 malformed or hostile requests (random and truncated
  bytes, wrong types, huge arrays, NaN, deep nesting, limits exceeded), each of
  which must get an error reply, while the coordinator keeps answering correctly.
- Load: 50 concurrent clients; every query is answered correctly or refused as
  busy, memory stays bounded, and no worker is lost.
"""

from __future__ import annotations

import json
import math
import resource
import threading

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stackcause.coordinator.embedded import EmbeddedFarm
from stackcause.coordinator.service import CoordinatorConfig
from stackcause.coordinator.dispatch import DispatchConfig
from stackcause import Client, protocol
from stackcause.errors import Busy

from .towers import column

pytestmark = pytest.mark.farm

VALID = {"tower": column([0.0, 0.01]).to_dict(), "samples": 20, "seed": 1}
HOSTILE_VALUES = [
    None, True, -1, 0, 2**70, -(2**70), math.nan, math.inf, -math.inf, 1e308, "", "x" * 10_000,
    [], {}, [0.1] * 50_000, {"a": {"b": {"c": []}}}, b"\x00" * 100, [[[[[[[[[[1]]]]]]]]]],
]


@pytest.fixture(scope="module")
def farm():
    config = CoordinatorConfig(dispatch=DispatchConfig(max_active_queries=8))
    with EmbeddedFarm(workers=2, backend="mujoco", config=config) as f:
        yield f


@pytest.fixture(scope="module")
def session(farm):
    with Client(farm.endpoint, timeout_s=60) as c:
        yield c.session


def send(session, payload: bytes, as_json: bool = False, name: str = "stability"):
    import zenoh

    kwargs = {"encoding": zenoh.Encoding.APPLICATION_JSON} if as_json else {}
    replies = list(session.get(protocol.api_key(name), payload=payload, timeout=30, **kwargs))
    assert len(replies) == 1
    return replies[0]


def nested(depth: int) -> object:
    value: object = 1
    for _ in range(depth):
        value = [value]
    return value


def mutate(path: list, value):
    req = json.loads(json.dumps(VALID))
    target = req
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return req


PATHS = [["tower"], ["samples"], ["seed"], ["sensor_noise"], ["backend"], ["settings"], ["tower", "blocks"],
         ["tower", "blocks", 0], ["tower", "blocks", 0, "size"], ["tower", "blocks", 0, "mass"],
         ["tower", "blocks", 0, "position"], ["tower", "blocks", 1, "position", 2], ["tower", "blocks", 0, "size", 1],
         ["tower", "blocks", 1, "orientation"], ["tower", "blocks", 1, "friction"], ["tower", "blocks", 0, "name"]]

hostile_values = st.one_of(
    st.sampled_from(HOSTILE_VALUES),
    st.floats(allow_nan=True, allow_infinity=True).filter(lambda f: not math.isfinite(f) or f < 0 or f > 1e6),
    st.text(max_size=20),
    st.lists(st.integers(), max_size=5),
)

def locally_valid(request) -> bool:
    """A few mutations leave a valid request (seed 0, a new name, friction 0): those are not hostile."""
    from stackcause.coordinator.requests import Limits, parse_stability
    from stackcause.errors import StackcauseError

    try:
        parse_stability(request, Limits())
    except StackcauseError:
        return False
    return True


requests = st.one_of(
    st.binary(max_size=200).map(lambda b: ("bytes", b)),
    st.integers(1, len(msgpack.packb(VALID)) - 1).map(lambda n: ("bytes", msgpack.packb(VALID)[:n])),
    st.tuples(st.sampled_from(PATHS), hostile_values).map(lambda pv: mutate(*pv)).filter(
        lambda req: not locally_valid(req)
    ).map(lambda req: ("map", req)),
    st.integers(200, 5000).map(lambda d: ("bytes", b"\x91" * d + b"\x01")),  # deep msgpack nesting
    st.integers(200, 5000).map(lambda d: ("json", "[" * d + "]" * d)),
    st.sampled_from([{"samples": 10**9}, {"samples": 0}, {"extra": 1}, {"v": 2}, {"seed": -5}]).map(
        lambda extra: ("map", {**VALID, **extra})
    ),
    st.integers(33, 80).map(lambda n: ("map", {"tower": {"blocks": [{"name": f"b{k}", "size": [0.05, 0.05, 0.05],
                                                                     "mass": 0.1, "position": [0, 0, 0.025 + 0.05 * k]}
                                                                    for k in range(n)]} if n <= 64 else {"blocks": [1] * n}})),
    st.just(("map", {"tower": {"blocks": [{"name": "a", "size": [0.05] * 3, "mass": 0.1, "position": [0, 0, 0.5]}]}})),
    st.just(("json", "{\"tower\": NaN}")),
    st.just(("bytes", b"")),
)

fuzz_count = {"n": 0}


@settings(max_examples=1000, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.data_too_large])
@given(requests, st.booleans())
def test_hostile_requests_all_get_error_replies(session, request, as_json):
    kind, body = request
    if kind == "map":
        try:
            payload = json.dumps(body, allow_nan=True).encode() if as_json else msgpack.packb(body)
        except OverflowError:  # MessagePack has no integers beyond 64 bits; JSON does
            payload, as_json = json.dumps(body).encode(), True
        except TypeError:  # JSON has no bytes; MessagePack does
            payload, as_json = msgpack.packb(body), False
    elif kind == "json":
        payload, as_json = body.encode(), True
    else:
        payload = body
    reply = send(session, payload, as_json=as_json)
    assert reply.err is not None, f"no error for {payload[:80]!r}"
    raw = reply.err.payload.to_bytes()
    err = json.loads(raw) if as_json else msgpack.unpackb(raw)
    assert err["code"] in {"malformed", "invalid_input", "invalid_tower", "limit_exceeded", "no_workers"}, err
    assert err["message"]
    fuzz_count["n"] += 1


@pytest.mark.parametrize("body", [
    b"", b"\xc1", msgpack.packb([1]), msgpack.packb({}), msgpack.packb({"id": 5}), msgpack.packb({"id": None}),
    msgpack.packb({"id": ""}), msgpack.packb({"id": "x" * 65}), msgpack.packb({"id": ["a"]}),
], ids=["empty", "reserved-byte", "list", "no-id", "int", "null", "empty-id", "too-long", "list-id"])
def test_hostile_cancel_requests_get_error_replies(session, body):
    reply = send(session, body, name="cancel")
    assert reply.err is not None
    err = msgpack.unpackb(reply.err.payload.to_bytes())
    assert err["code"] in {"malformed", "invalid_input"} and err["message"], err


def test_cancelling_what_is_not_running_is_an_answer_not_an_error(session):
    reply = send(session, msgpack.packb({"id": "f" * 32}), name="cancel")
    assert msgpack.unpackb(reply.ok.payload.to_bytes()) == {"query": "cancel", "cancelled": False, "id": "f" * 32}


def test_the_fuzz_ran_a_thousand_requests_and_the_coordinator_still_answers(session):
    assert fuzz_count["n"] >= 1000
    reply = send(session, msgpack.packb(VALID))
    assert reply.ok is not None
    answer = msgpack.unpackb(reply.ok.payload.to_bytes())
    assert answer["deterministic"] and answer["samples"] == 1  # VALID has no noise: one rollout decides


def test_fifty_concurrent_clients_are_answered_or_refused_as_busy(farm):
    with Client(farm.endpoint) as c:
        expected = c.stability(column([0.0, 0.01]), samples=40, seed=3, sensor_sigma_m=0.004)
        before_workers = len(c.status()["workers"])
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    outcomes: list[object] = []
    lock = threading.Lock()
    barrier = threading.Barrier(50)

    def one_client() -> None:
        try:
            with Client(farm.endpoint, timeout_s=120) as client:
                barrier.wait(30)
                result: object = client.stability(column([0.0, 0.01]), samples=40, seed=3, sensor_sigma_m=0.004)
        except Busy as exc:
            result = exc
        except BaseException as exc:  # reported by the assertion below
            result = exc
        with lock:
            outcomes.append(result)

    threads = [threading.Thread(target=one_client) for _ in range(50)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    assert len(outcomes) == 50
    busy = [o for o in outcomes if isinstance(o, Busy)]
    answered = [o for o in outcomes if isinstance(o, dict)]
    assert len(busy) + len(answered) == 50, [o for o in outcomes if not isinstance(o, (Busy, dict))]
    assert answered, "at least the first queries must be answered"
    for a in answered:
        assert a["p_stable"] == expected["p_stable"] and a["blocks"] == expected["blocks"]
    rss_growth_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before) / 1024
    assert rss_growth_mb < 400
    with Client(farm.endpoint) as c:
        status = c.status()
    assert len(status["workers"]) == before_workers == 2
    assert status["queries_active"] == 0 and status["jobs_in_flight"] == 0
    print(f"\nload: {len(answered)} answered, {len(busy)} busy, max RSS growth {rss_growth_mb:.0f} MB")
