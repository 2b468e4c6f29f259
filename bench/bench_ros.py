"""What the ROS shell adds to a query: the same stability query through the API and through ROS.

    python -m bench.bench_ros [--calls N] [--samples N] [--seed S]

An embedded farm (one MuJoCo worker), the ROS shell on its session, and a second Zenoh session as the
caller. Calls alternate between the API (stackcause.Client) and the ROS service (an rmw_zenoh request:
CDR payload, 33-byte attachment), same tower and seed, so the two columns see the same load. Also the
shell's own work per request, in-process: CDR decode, conversion to the API's request, the typed response
and its CDR.
"""

from __future__ import annotations

import argparse
import statistics
import time


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="bench_ros")
    parser.add_argument("--calls", type=int, default=30)
    parser.add_argument("--samples", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.calls = 10

    import zenoh

    from stackcause.client import Client
    from stackcause.coordinator.embedded import EmbeddedFarm
    from stackcause.ros import convert, rmw
    from stackcause.ros.frames import Frames
    from stackcause.ros.interfaces import load_interfaces
    from stackcause.ros.shell import RosShell
    from stackcause.zenoh_config import make_config

    itf = load_interfaces()
    request = itf.new("stackcause_interfaces/srv/Stability_Request", samples=args.samples, seed=args.seed)
    request.tower.header.frame_id = "table"
    blocks = []
    for k, (name, x) in enumerate((("base", 0.0), ("middle", 0.004), ("top", 0.008))):
        b = itf.new("stackcause_interfaces/msg/Block", name=name, mass_kg=0.1, friction=0.5)
        b.size.x = b.size.y = b.size.z = 0.05
        b.pose.position.x, b.pose.position.z, b.pose.orientation.w = x, 0.025 + 0.05 * k, 1.0
        blocks.append(b)
    request.tower.blocks = blocks
    request.sensor_noise.sigma_x_m = request.sensor_noise.sigma_y_m = 0.002
    payload = itf.serialize(request, "stackcause_interfaces/srv/Stability_Request")
    api_request = convert.stability_request(request, Frames())

    # the shell's own work per request, no network
    answer_shape = {"p_stable": 0.9, "ci": [0.8, 0.95], "samples": args.samples, "stood": 18, "rollouts": args.samples,
                    "backend": "mujoco", "elapsed_s": 0.1,
                    "blocks": [{"name": b.name, "p_fell": 0.1} for b in blocks]}
    rounds = 2000
    started = time.perf_counter()
    for _ in range(rounds):
        decoded = itf.deserialize(payload, "stackcause_interfaces/srv/Stability_Request")
        convert.stability_request(decoded, Frames())
        itf.serialize(convert.stability_response(itf, answer_shape), "stackcause_interfaces/srv/Stability_Response")
    shell_us = (time.perf_counter() - started) / rounds * 1e6

    with EmbeddedFarm(workers=1, backend="mujoco") as farm, RosShell(farm.session) as shell, \
            zenoh.open(make_config(mode="client", connect=[farm.endpoint])) as caller, \
            Client(session=caller, timeout_s=120) as client:
        key = shell.endpoints["/stackcause/stability"]
        api_s, ros_s = [], []
        for call in range(args.calls + 2):  # the first two warm both paths up
            t0 = time.perf_counter()
            direct = client.query("stability", api_request)
            t1 = time.perf_counter()
            attachment = rmw.Attachment(call, time.time_ns(), bytes(16)).to_bytes()
            replies = list(caller.get(key, payload=payload, attachment=attachment, timeout=120.0))
            t2 = time.perf_counter()
            response = itf.deserialize(replies[0].ok.payload.to_bytes(), "stackcause_interfaces/srv/Stability_Response")
            assert response.success and response.stands.p == direct["p_stable"], (response, direct["p_stable"])
            if call >= 2:
                api_s.append(t1 - t0)
                ros_s.append(t2 - t1)
    api_ms, ros_ms = statistics.median(api_s) * 1e3, statistics.median(ros_s) * 1e3
    print(f"stability, {len(blocks)} blocks, {args.samples} samples, seed {args.seed}, {args.calls} calls each "
          f"(alternating), one MuJoCo worker:")
    print(f"  API (stackcause.Client)  median {api_ms:7.2f} ms")
    print(f"  ROS service (rmw_zenoh)  median {ros_ms:7.2f} ms   ratio {ros_ms / api_ms:.2f}, "
          f"difference {ros_ms - api_ms:+.2f} ms")
    print(f"  the shell's own work per request (CDR in, conversion, typed response, CDR out): {shell_us:.0f} us")


if __name__ == "__main__":
    main()
