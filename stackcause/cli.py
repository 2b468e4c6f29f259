"""stackcause: stability, next-best placement and counterfactual explanations for block towers.

Query commands (``predict``; ``place`` and ``explain`` later) talk to a
coordinator over Zenoh: the one at ``--connect`` if given, otherwise an
embedded farm started for the call (a coordinator in this process and one
worker process per core on loopback) and stopped afterwards.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from . import __version__, defaults
from .eta import WorkEstimate, format_duration
from .zenoh_config import open_checked
from . import config as configfile
from .errors import StackcauseError


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if not getattr(args, "verbose", False) else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not hasattr(args, "func"):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except StackcauseError as exc:
        print(f"stackcause: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        if type(exc).__name__ != "ZError":
            raise
        # A zenoh session that would not open (an endpoint it cannot bind or reach, a TLS file it cannot use):
        # the message, not a traceback of this program.
        from .zenoh_config import zenoh_error_text

        print(f"stackcause: error: zenoh: {zenoh_error_text(exc)}", file=sys.stderr)
        return 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stackcause", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"stackcause {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log what the farm is doing")
    sub = parser.add_subparsers(metavar="COMMAND")

    p = sub.add_parser("predict", help="probability that each tower stands, P(Y | z0, do(A=NULL))")
    p.add_argument("towers", nargs="+", type=Path, metavar="TOWER.json|IMAGE.png",
                   help="tower files, or images / marker-pose files perceived with --camera and --catalog")
    p.add_argument("--samples", type=int, default=defaults.SAMPLES,
                   help=f"Monte Carlo samples of the true state (default {defaults.SAMPLES})")
    p.add_argument("--seed", type=int, default=defaults.SEED)
    p.add_argument("--sensor-sigma", type=float, default=defaults.SENSOR_SIGMA_M, action=_Given, metavar="METRES",
                   help="standard deviation of every block's observed x and y (default 0: no noise, deterministic; "
                        "for an image, the camera file's measured sensor_noise)")
    p.add_argument("--sensor-sigma-yaw", type=float, default=defaults.SENSOR_SIGMA_YAW_RAD, action=_Given,
                   metavar="RADIANS")
    _perception_arguments(p, required=False)
    _farm_arguments(p)
    _physics_only_argument(p)
    p.add_argument("--json", action="store_true", help="one JSON object per tower per line")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                   help="draw each tower coloured by its blocks' fall probability (FILE-<n>.png for several)")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("explain", help="why did the tower fall (or stand)? counterfactual PN/PS/PNS per cause")
    p.add_argument("episode", type=Path, metavar="EPISODE.json", help="an episode file (docs/explain.md)")
    p.add_argument("--samples", type=int, default=defaults.EXPLAIN_SAMPLES,
                   help=f"abduction samples (default {defaults.EXPLAIN_SAMPLES})")
    p.add_argument("--min-accepted", type=int, default=None, metavar="N",
                   help="draw more samples until N are consistent with the evidence (up to --max-samples)")
    p.add_argument("--max-samples", type=int, default=None, metavar="N",
                   help="with --min-accepted: at most N abduction samples in all (default 10 x --samples)")
    p.add_argument("--seed", type=int, default=defaults.SEED)
    p.add_argument("--redecide", action="store_true",
                   help="also let the robot decide again: its threshold-centroid placement policy re-run on the corrected "
                        "belief of the first 20 consistent samples (the sensor_redecided cause; its cost in rollouts "
                        "is reported)")
    _farm_arguments(p)
    p.add_argument("--json", action="store_true", help="print the answer as one JSON object")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                   help="PN/PS/PNS bars per cause, and the factual beside the counterfactual tower for the top cause")
    p.set_defaults(func=cmd_explain)

    p = sub.add_parser("place", help="where should the next block go? P(stands | z0, do(A=a)) over a grid on the top face")
    p.add_argument("tower", type=Path, metavar="TOWER.json|IMAGE.png",
                   help="a tower file, or an image / marker-pose file perceived with --camera and --catalog")
    p.add_argument("--block", type=Path, required=True, metavar="BLOCK.json|NAME",
                   help="the next block: a file with size, mass, friction, or (with --catalog) a catalogue block's name")
    p.add_argument("--grid", type=int, default=defaults.GRID,
                   help=f"N x N candidate positions on the top face (default {defaults.GRID})")
    p.add_argument("--threshold", type=float, default=defaults.THRESHOLD,
                   help=f"P(stable) a candidate must reach (default {defaults.THRESHOLD:g})")
    p.add_argument("--samples-per-candidate", type=int, default=defaults.SAMPLES_PER_CANDIDATE, metavar="N",
                   help=f"per-candidate cap (default {defaults.SAMPLES_PER_CANDIDATE})")
    p.add_argument("--sensor-sigma", type=float, default=defaults.SENSOR_SIGMA_M, action=_Given, metavar="METRES",
                   help="standard deviation of every block's observed x and y (default 0: no noise; for an image, "
                        "the camera file's measured sensor_noise)")
    p.add_argument("--sensor-sigma-yaw", type=float, default=defaults.SENSOR_SIGMA_YAW_RAD, action=_Given,
                   metavar="RADIANS")
    p.add_argument("--actuation-sigma", type=float, default=defaults.ACTUATION_SIGMA_M, metavar="METRES",
                   help="standard deviation of the executed placement's x and y (default 0: no noise)")
    p.add_argument("--support", default=None, metavar="NAME", help="place on this block (default: the highest top)")
    p.add_argument("--yaws", type=float, nargs="+", default=None, metavar="RADIANS",
                   help="candidate yaws relative to the support block (default 0)")
    p.add_argument("--strategy", choices=("centroid", "argmax"), default=defaults.STRATEGY)
    p.add_argument("--seed", type=int, default=defaults.SEED)
    p.add_argument("--exhaustive", action="store_true", help="sample every candidate to the cap (no adaptive stopping)")
    _physics_only_argument(p)
    p.add_argument("--impute", choices=("convex", "none"), default=None,
                   help="adaptive mode: infer outcomes from per-sample convexity of the stable set (convex, the "
                        "default) or simulate every outcome used (none)")
    p.add_argument("--no-given-standing", dest="given_standing", action="store_false",
                   help="do not condition the belief on the observed tower standing (default: condition, "
                        "docs/placement.md)")
    _farm_arguments(p)
    p.add_argument("--json", action="store_true", help="print the answer as one JSON object")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                   help="heatmap of P(stable) over the grid beside the tower with the block at the chosen pose")
    _perception_arguments(p, required=False)
    p.set_defaults(func=cmd_place)

    _build_subcommand(sub)

    p = sub.add_parser("perceive", help="the tower in a camera image (ArUco/AprilTag markers) or in a list of marker poses")
    p.add_argument("source", type=Path, metavar="IMAGE.png|MARKERS.json",
                   help="an image, or marker poses another detector estimated (docs/perception.md)")
    _perception_arguments(p, required=True)
    p.add_argument("--out", type=Path, default=None, metavar="TOWER.json", help="write the perceived tower (the tower format)")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                   help="the image with the detections and the reconstruction, beside the reconstructed tower")
    p.add_argument("--json", action="store_true", help="print the reconstruction as one JSON object")
    p.set_defaults(func=cmd_perceive)


    p = sub.add_parser("demo", help="the tour on one tower: stability, placement heatmap, a failed placement explained")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="folder for the pictures (default out/demo)")
    p.add_argument("--samples", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    _farm_arguments(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("warm", help="this user's warm local farms (started by query commands): list them, or --stop them")
    p.add_argument("--stop", action="store_true", help="end them now instead of after their idle time")
    p.set_defaults(func=cmd_warm)

    p = sub.add_parser("examples", help="list the example towers, blocks and episodes that ship with stackcause")
    p.add_argument("--copy", type=Path, default=None, metavar="DIR", help="copy them into DIR (created if missing)")
    p.add_argument("--force", action="store_true", help="with --copy: overwrite files of the same name")
    p.set_defaults(func=cmd_examples)

    p = sub.add_parser("evaluate", help="episodes of the stacking task against a world: accuracy, Brier, success per strategy")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--blocks", default="2..4", metavar="K..M", help="initial tower sizes (default 2..4)")
    p.add_argument("--place", type=int, default=2, metavar="N", help="blocks to place per episode (default 2)")
    p.add_argument("--offset", type=float, default=0.006, metavar="METRES",
                   help="initial towers: x, y offset per level uniform in +-METRES (default 0.006)")
    p.add_argument("--margin", default=None, metavar="LO..HI",
                   help="near-limit initial towers: offsets scaled so the static margin is uniform in LO..HI metres")
    p.add_argument("--sensor-sigma", type=float, default=0.002, metavar="METRES", help="default 0.002")
    p.add_argument("--actuation-sigma", type=float, default=0.003, metavar="METRES", help="default 0.003")
    p.add_argument("--model-backend", default=None, help="backend of the model's rollouts on the farm (default mujoco)")
    p.add_argument("--world-backend", default="pybullet", help="backend of the world, run in this process (default pybullet)")
    p.add_argument("--strategy", nargs="+", default=None, metavar="NAME",
                   help="centroid argmax centre com random (default: all)")
    p.add_argument("--grid", type=int, default=5, help="placement grid N x N (default 5)")
    p.add_argument("--samples-per-candidate", type=int, default=40, metavar="N", help="per-candidate cap (default 40)")
    p.add_argument("--threshold", type=float, default=0.9)
    p.add_argument("--no-given-standing", dest="given_standing", action="store_false",
                   help="the model's belief ignores that the observed tower stands (default: conditioned on it)")
    p.add_argument("--predict-towers", type=int, default=20, metavar="N",
                   help="stability prediction: towers to predict against the world (default 20; 0: none)")
    p.add_argument("--predict-margin", default="-0.006..0.006", metavar="LO..HI",
                   help="their true static margin, uniform in LO..HI metres; below 0 they topple "
                        "(default -0.006..0.006; write --predict-margin=-0.004..0.004 for a negative LO)")
    p.add_argument("--predict-samples", type=int, default=100, metavar="N", help="rollouts per prediction (default 100)")
    p.add_argument("--predict-sweep", type=float, nargs="*", default=None, metavar="METRES",
                   help="with --report: the stability prediction again at these sensor sigmas (same towers)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the results (metrics and per-step records) as JSON")
    p.add_argument("--report", type=Path, nargs="?", const=Path("out/evaluation"), default=None, metavar="DIR",
                   help="write DIR/report.md with plots (DIR default out/evaluation)")
    p.add_argument("--sweep", type=float, nargs="*", default=None, metavar="METRES",
                   help="with --report: actuation sigmas for the success-versus-noise plot (default 0.001 0.003 0.006 0.01)")
    p.add_argument("--sweep-sensor", action="store_true", help="sweep the sensor sigma instead of the actuation sigma")
    p.add_argument("--sweep-episodes", type=int, default=None, metavar="N", help="episodes per sweep point (default --episodes)")
    p.add_argument("--examples", type=int, default=2, help="with --report: example episodes with heatmaps (default 2)")
    _farm_arguments(p)
    _add_evaluation_mismatch_flags(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("worker", help="run a worker process that serves rollout jobs")
    p.add_argument("--backend", default=None, help="physics backend plugin (default mujoco)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--threads", type=int, default=None, help="executor threads, each with its own engine (default 1)")
    p.add_argument("--name", default=None,
                   help="this machine's worker name (default: the host name; with a deploy/ router, the NAME of "
                        "its worker-NAME credential)")
    p.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                   help="exit when process PID is gone (the embedded farm passes its own pid)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE", help="worker TOML config")
    p.set_defaults(func=cmd_worker)

    p = sub.add_parser("serve", help="run the coordinator: the query API and dispatch")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--backend", default=None, help="default backend for queries that name none")
    p.add_argument("--config", type=Path, default=None, metavar="FILE", help="coordinator TOML config")
    p.add_argument("--ros", action="store_true", help="also serve the ROS 2 services and actions over rmw_zenoh "
                   "(docs/ros2.md; the --ros-* options below)")
    _ros_arguments(p)
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("ros", help="serve the ROS 2 services and actions over rmw_zenoh for a coordinator (docs/ros2.md)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", required=True,
                   help="the Zenoh router (or coordinator) the ROS 2 robots and the coordinator share")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE", help="zenoh JSON5 config (TLS, credentials)")
    _ros_arguments(p)
    p.set_defaults(func=cmd_ros)

    p = sub.add_parser("router", help="run a Zenoh router for several machines (default: loopback only)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help=f"where to listen (default {DEFAULT_ROUTER_LISTEN}, this machine only)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="zenoh JSON5 config (deploy/router.json5: TLS, passwords, access control)")
    p.add_argument("--print-acl", action="store_true",
                   help="print the access control with the per-worker and per-client rules added, and exit")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("status", help="workers, jobs in flight, throughput and recent errors")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", required=True)
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("backends", help="list the physics backends the installed plugins provide")
    p.set_defaults(func=cmd_backends)
    return parser


def _ros_arguments(p: argparse.ArgumentParser) -> None:
    import os

    domain = os.environ.get("ROS_DOMAIN_ID", "0")
    p.add_argument("--ros-domain-id", type=int, default=int(domain) if domain.isdigit() else 0, metavar="N",
                   help="ROS_DOMAIN_ID of the robots (default: $ROS_DOMAIN_ID or 0)")
    p.add_argument("--ros-node-name", default="stackcause", metavar="NAME", help="the ROS node's name (default stackcause)")
    p.add_argument("--ros-namespace", default="/", metavar="NS", help="the ROS node's namespace (default /)")
    p.add_argument("--ros-table-frame", default="table", metavar="FRAME",
                   help="the frame of the tower format: z up, the table top at z = 0 (default table)")
    p.add_argument("--ros-frame", action="append", default=[], metavar="NAME=x,y,z[,yaw|,qx,qy,qz,qw]",
                   help="another frame ROS requests may use: its pose in the table frame (repeatable)")


def _ros_config(args: argparse.Namespace) -> Any:
    from stackcause.ros.frames import Frames, parse_frame
    from stackcause.ros.shell import RosConfig

    frames = Frames(args.ros_table_frame, dict(parse_frame(spec) for spec in args.ros_frame))
    return RosConfig(domain_id=args.ros_domain_id, node_name=args.ros_node_name, namespace=args.ros_namespace,
                     frames=frames)


class _Given(argparse.Action):
    """Stores the value and notes that it was given (so a camera file's measured noise does not override it)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        setattr(namespace, self.dest, values)
        setattr(namespace, f"{self.dest}_given", True)


def _perception_arguments(p: argparse.ArgumentParser, required: bool) -> None:
    g = p.add_argument_group("perception (an image or marker poses instead of a tower file; docs/perception.md)")
    g.add_argument("--camera", type=Path, default=None, required=required, metavar="CAMERA.json",
                   help="intrinsics, distortion, and table_from_camera or the table board")
    g.add_argument("--catalog", type=Path, default=None, required=required, metavar="BLOCKS.json",
                   help="the block catalogue: sizes, masses, colours, markers")
    g.add_argument("--absent", nargs="+", default=[], metavar="NAME",
                   help="catalogue blocks that are not in view (otherwise a block not seen is an error)")
    g.add_argument("--ignore-unknown", action="store_true", help="ignore markers on no catalogue block (default: an error)")
    g.add_argument("--max-residual-px", type=float, default=None, metavar="PX",
                   help="how far (rms) a resting block may be from its markers' corners (default 3)")
    g.add_argument("--agreement-px", type=float, default=None, metavar="PX",
                   help="how far one block's markers may disagree in the image (default 3)")
    g.add_argument("--tilt-tolerance", type=float, default=None, metavar="DEGREES",
                   help="conditioning: largest tilt laid flat (default 5)")
    g.add_argument("--position-tolerance", type=float, default=None, metavar="METRES",
                   help="conditioning: largest gap, overlap or interpenetration corrected (default 0.01)")


def _perception_options(args: argparse.Namespace, extra_absent: Sequence[str] = ()) -> Any:
    from .conditioning import Tolerances
    from .perception import ReconstructionOptions

    tol = {k: v for k, v in (("tilt_deg", args.tilt_tolerance), ("position_m", args.position_tolerance)) if v is not None}
    opt = {k: v for k, v in (("max_residual_px", args.max_residual_px), ("agreement_px", args.agreement_px))
           if v is not None}
    return ReconstructionOptions(absent=tuple(args.absent) + tuple(n for n in extra_absent if n not in args.absent),
                                 ignore_unknown=args.ignore_unknown, conditioning=Tolerances(**tol), **opt)


def _observed(path: Path, args: argparse.Namespace, extra_absent: Sequence[str] = ()) -> tuple[Any, Any]:
    """The tower in ``path``: a tower file as written, or an image / marker-pose file perceived (and the perception)."""
    from .perception.detection import is_perception_input
    from .tower import load_tower

    if not is_perception_input(path):
        # the observation as read goes to the coordinator, which conditions it and reports what it changed;
        # conditioning it here too fails fast on a bad file, before a farm starts
        load_tower(path)
        return load_tower(path, check_physics=False), None
    if args.camera is None or args.catalog is None:
        raise StackcauseError(f"{path} is an image or marker-pose file: give --camera CAMERA.json and --catalog "
                              "BLOCKS.json to perceive it", field="camera")
    from .perception import load_camera, load_catalog, perceive

    seen = perceive(path, load_camera(args.camera), load_catalog(args.catalog), _perception_options(args, extra_absent))
    return seen.tower, seen


def _sensor_sigmas(args: argparse.Namespace, seen: Any, default_m: float = 0.0,
                   default_yaw_rad: float = 0.0) -> tuple[float, float, str]:
    """The sensor noise a query uses: as given, else an image's camera's measured noise, else the default."""
    noise = seen.camera.sensor_noise if seen is not None and seen.camera is not None else None
    given_xy, given_yaw = getattr(args, "sensor_sigma_given", False), getattr(args, "sensor_sigma_yaw_given", False)
    xy = args.sensor_sigma if given_xy or noise is None else max(noise.sigma_x_m, noise.sigma_y_m)
    yaw = args.sensor_sigma_yaw if given_yaw or noise is None else noise.sigma_yaw_rad
    source = "as given" if given_xy else ("the camera file's measured sensor_noise" if noise is not None else "the default")
    return xy, yaw, source


def _perceived_text(path: Path, seen: Any, sigmas: tuple[float, float, str]) -> str:
    return (f"{path}: perceived {seen.tower.n_blocks} blocks ({seen.reconstruction.view.source}); sensor noise "
            f"{sigmas[0] * 1000:.2f} mm, {sigmas[1]:.4f} rad ({sigmas[2]})")


def _farm_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", default=None, help="physics backend (default: the coordinator's, mujoco)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="use a running coordinator (default: start an embedded farm)")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="zenoh JSON5 config for the client (TLS, credentials)")
    p.add_argument("--workers", type=int, default=None, help="embedded farm: worker processes (default: one per core)")
    p.add_argument("--cold", action="store_true",
                   help="start a farm for this command only (default: reuse this user's warm local farm, started on "
                        "first use and ending itself after 120 s unused; STACKCAUSE_WARM_FARM=0 turns it off)")
    p.add_argument("--timeout", type=float, default=defaults.TIMEOUT_S, metavar="SECONDS",
                   help=f"how long to wait for an answer before cancelling the query (default {defaults.TIMEOUT_S:g})")


@contextlib.contextmanager
def _client(args: argparse.Namespace) -> Iterator[Any]:
    """A client of the coordinator named on the command line, or of an embedded farm."""
    from .client import Client

    if args.connect:
        with Client(args.connect, config_file=args.zenoh_config, timeout_s=args.timeout) as client:
            yield client
        return
    from stackcause.coordinator import warm
    from stackcause.coordinator.embedded import EmbeddedFarm

    backend = args.backend or defaults.BACKEND
    if warm.enabled() and not getattr(args, "cold", False):  # this user's warm farm (coordinator/warm.py)
        with warm.warm_client(backend, args.workers, timeout_s=args.timeout) as client:
            yield client
        return
    # a farm for this command only: its query starts once the first worker is in (the others join as it runs)
    with EmbeddedFarm(workers=args.workers, backend=backend, ready_workers=1) as farm:
        for other in getattr(args, "extra_backends", ()):  # an ensemble's other engines: a worker each
            farm.add_worker(backend=other)
            if farm.service is not None and not farm.service.wait_for_workers(1, other, 60.0):
                raise StackcauseError(f"no {other} worker joined the embedded farm", field="ensemble")
        with Client(farm.endpoint, timeout_s=args.timeout) as client:
            yield client


class ProgressBar:
    """A one-line progress bar on stderr, drawn only for a terminal and for long work."""

    def __init__(self, label: str, enabled: bool | None = None, delay_s: float = 1.0):
        self.label = label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.started = time.monotonic()
        self.delay_s = delay_s
        self.drawn = False

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or time.monotonic() - self.started < self.delay_s or total <= 0:
            return
        width = 30
        filled = int(width * min(1.0, done / total))
        sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} rollouts")
        sys.stderr.flush()
        self.drawn = True

    def close(self) -> None:
        if self.drawn:
            sys.stderr.write("\r\033[K")
            sys.stderr.flush()


@contextlib.contextmanager
def _progress(label: str) -> Iterator[ProgressBar]:
    bar = ProgressBar(label)
    try:
        yield bar
    finally:
        bar.close()


def _emit(answer: dict[str, Any], as_json: bool, text: str, draw: Callable[[], Path] | None = None) -> None:
    """One answer on stdout: a JSON line, or the human text and where its picture went.

    The text comes first and the picture (``draw``, which imports matplotlib) after it, so the answer is on
    the screen while the picture is drawn; a JSON line carries the picture's path, so it waits for it."""
    if as_json:
        if draw is not None:
            answer["plot"] = str(draw())
        print(json.dumps(answer), flush=True)
        return
    print(text, flush=True)
    if answer.get("conditioning"):
        from .conditioning import format_conditioning

        print(format_conditioning(answer["conditioning"]), flush=True)
    cert = answer.get("certification")
    if cert and cert.get("certified"):
        print(f"  outcomes: {cert['simulated']} simulated, {cert['certified']} certified by the static-equilibrium "
              f"oracle ({'stands only: margin beyond' if cert.get('outcomes') == 'stood only' else 'margin beyond'} "
              f"{cert['bound']:.0%} of the width{'' if cert.get('outcomes') == 'stood only' else ' either way'}; "
              "--physics-only simulates all)",
              flush=True)
    if draw is not None:
        print(f"  picture: {draw()}", flush=True)


def _require_pictures(args: argparse.Namespace) -> None:
    """``--plot`` without matplotlib: say so before any work starts."""
    if getattr(args, "plot", None) is not None and not pictures_available():
        raise StackcauseError(f"--plot needs matplotlib, which is not installed; {PLOTS_HINT}", field="plot")


PLOTS_HINT = "install it with: pip install 'stackcause[plots]'"


def pictures_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("matplotlib") is not None


def _physics_only_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--physics-only", action="store_true",
                   help="simulate every outcome (default: outcomes the static-equilibrium oracle settles clear of "
                        "the limit are certified without a rollout; docs/benchmarks.md)")


def cmd_predict(args: argparse.Namespace) -> int:
    _require_pictures(args)
    towers = [(path, *_observed(path, args)) for path in args.towers]  # fail fast on a bad file or image
    with _client(args) as client:
        for k, (path, tower, seen) in enumerate(towers):
            sigma_m, sigma_yaw, source = _sensor_sigmas(args, seen, defaults.SENSOR_SIGMA_M, defaults.SENSOR_SIGMA_YAW_RAD)
            if seen is not None and not args.json:
                print(_perceived_text(path, seen, (sigma_m, sigma_yaw, source)), flush=True)
            with _progress(str(path)) as bar:
                answer = client.stability(
                    tower,
                    samples=args.samples,
                    seed=args.seed,
                    sensor_sigma_m=sigma_m,
                    sensor_sigma_yaw_rad=sigma_yaw,
                    backend=args.backend,
                    progress=bar,
                    **({"physics_only": True} if args.physics_only else {}),
                )
            answer = {"tower": str(path), **answer}
            if seen is not None:
                answer["perception"] = seen.reconstruction.to_dict()
            draw = None
            if args.plot is not None:
                target = args.plot if len(towers) == 1 else args.plot.with_name(f"{args.plot.stem}-{k + 1}{args.plot.suffix}")
                draw = functools.partial(_stability_picture, tower, answer, target, path.name)
            _emit(answer, args.json, format_stability(answer), draw)
    return 0


def _stability_picture(tower: Any, answer: dict[str, Any], target: Path, name: str) -> Path:
    from .pictures import stability_picture

    return stability_picture(tower, answer, target, title=f"{name}: P(stands) = {answer['p_stable']:.3f}")


def cmd_explain(args: argparse.Namespace) -> int:
    from stackcause.coordinator.episodes import load_episode
    from stackcause.coordinator.explain import format_explanation

    _require_pictures(args)
    episode = load_episode(args.episode)  # fail fast on a bad file, before a farm starts
    with _client(args) as client:
        with _progress(str(args.episode)) as bar:
            options = {k: v for k, v in (("min_accepted", args.min_accepted), ("max_samples", args.max_samples))
                       if v is not None}
            if args.redecide:
                options["redecide"] = True
            answer = client.explain(episode, samples=args.samples, seed=args.seed, backend=args.backend, progress=bar,
                                    **options)
    answer = {"episode_file": str(args.episode), **answer}
    draw = None
    if args.plot is not None:
        from .pictures import explanation_picture

        draw = functools.partial(explanation_picture, episode, answer, args.plot)
    _emit(answer, args.json, format_explanation(answer), draw)
    return 0


def cmd_place(args: argparse.Namespace) -> int:
    from stackcause.coordinator.placement import format_placement

    from .client import load_json_file

    _require_pictures(args)
    block_name = None
    if args.catalog is not None and not args.block.is_file():
        from .perception import load_catalog

        catalog = load_catalog(args.catalog)
        if str(args.block) not in catalog.names:
            raise StackcauseError(f"--block {args.block}: neither a file nor a block of {args.catalog} "
                                  f"({', '.join(catalog.names)})", field="block")
        spec = catalog.block_named(str(args.block))
        block_name = spec.name
        block = {"name": spec.name, "size": list(spec.size_m), "mass": spec.mass_kg, "friction": spec.friction}
    else:
        block = load_json_file(args.block, "block")
    # the block to place is not in the tower: a catalogue block named by --block is not looked for in the image
    tower, seen = _observed(args.tower, args, extra_absent=(block_name,) if block_name else ())
    sigma_m, sigma_yaw, source = _sensor_sigmas(args, seen, defaults.SENSOR_SIGMA_M, defaults.SENSOR_SIGMA_YAW_RAD)
    if seen is not None and not args.json:
        print(_perceived_text(args.tower, seen, (sigma_m, sigma_yaw, source)), flush=True)
    options = _placement_options(args)
    if args.support is not None:
        options["support"] = args.support
    if args.impute is not None:
        options["impute"] = args.impute
    with _client(args) as client:
        with _progress(str(args.tower)) as bar:
            answer = client.placement(
                tower, block, grid=args.grid, threshold=args.threshold, samples_per_candidate=args.samples_per_candidate,
                sensor_sigma_m=sigma_m, sensor_sigma_yaw_rad=sigma_yaw, actuation_sigma_m=args.actuation_sigma,
                strategy=args.strategy, seed=args.seed, exhaustive=args.exhaustive, backend=args.backend, progress=bar,
                **options,
            )
    answer = {"tower": str(args.tower), **answer}
    if seen is not None:
        answer["perception"] = seen.reconstruction.to_dict()
    draw = None
    if args.plot is not None:
        from .pictures import placement_picture

        draw = functools.partial(placement_picture, tower, answer, args.plot, title=args.tower.name)
    _emit(answer, args.json, format_placement(answer), draw)
    return 0


def _build_subcommand(sub: Any) -> None:
    """``stackcause build``: the sequence query (docs/sequence.md)."""
    from stackcause.coordinator.sequence.model import (DEFAULT_BEAM, DEFAULT_BUDGET, DEFAULT_SEQUENCE_GRID,
                                                       DEFAULT_SEQUENCE_SAMPLES, MAX_HORIZON)

    p = sub.add_parser("build", help="which block next and where: plan the whole sequence with look-ahead")
    p.add_argument("tower", type=Path, metavar="TOWER.json", help="the observed tower")
    p.add_argument("--blocks", type=Path, nargs="+", required=True, metavar="BLOCK.json",
                   help="the blocks still to place (size, mass, friction), in order for --order fixed")
    p.add_argument("--order", choices=("fixed", "free"), default="fixed",
                   help="place the blocks as listed (fixed, default) or let the planner choose the order (free)")
    p.add_argument("--horizon", type=int, default=None, metavar="H",
                   help=f"steps to look ahead (default: every block, at most {MAX_HORIZON})")
    p.add_argument("--objective", choices=("complete", "height", "target"), default=None,
                   help="complete every block (default), maximise expected height, or reach --target-height")
    p.add_argument("--target-height", type=float, default=None, metavar="M",
                   help="reach this height (metres above the table); implies --objective target")
    p.add_argument("--threshold", type=float, default=0.0, metavar="P",
                   help="per-step P(stands) a step must reach, as in the centroid rule (default 0: none)")
    p.add_argument("--budget", type=int, default=DEFAULT_BUDGET, metavar="N",
                   help=f"rollouts the search may use (default {DEFAULT_BUDGET}); the best plan so far is returned")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="stop after S seconds with the best plan so far, marked partial (not reproducible)")
    p.add_argument("--samples", type=int, default=DEFAULT_SEQUENCE_SAMPLES, metavar="N",
                   help=f"samples per candidate at the last elimination round (default {DEFAULT_SEQUENCE_SAMPLES})")
    p.add_argument("--beam", type=int, default=DEFAULT_BEAM, help=f"beam width (default {DEFAULT_BEAM})")
    p.add_argument("--grid", type=int, default=DEFAULT_SEQUENCE_GRID,
                   help=f"N x N candidate positions per support face (default {DEFAULT_SEQUENCE_GRID})")
    p.add_argument("--yaws", type=float, nargs="+", default=None, metavar="RADIANS",
                   help="candidate yaws relative to the support block (default 0)")
    p.add_argument("--sensor-sigma", type=float, default=defaults.SENSOR_SIGMA_M, metavar="METRES")
    p.add_argument("--sensor-sigma-yaw", type=float, default=defaults.SENSOR_SIGMA_YAW_RAD, metavar="RADIANS")
    p.add_argument("--actuation-sigma", type=float, default=defaults.ACTUATION_SIGMA_M, metavar="METRES")
    p.add_argument("--seed", type=int, default=defaults.SEED)
    p.add_argument("--no-given-standing", dest="given_standing", action="store_false",
                   help="do not condition the belief on the observed tower standing")
    _physics_only_argument(p)
    _farm_arguments(p)
    p.add_argument("--json", action="store_true", help="print the answer as one JSON object")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png",
                   help="the tower with the planned blocks at their poses, coloured by P(step)")
    p.set_defaults(func=cmd_build)


def cmd_build(args: argparse.Namespace) -> int:
    from stackcause.coordinator.sequence import format_sequence

    from .client import load_json_file
    from .tower import load_tower

    _require_pictures(args)
    tower = load_tower(args.tower, check_physics=False)
    blocks = [load_json_file(path, f"blocks[{k}]") for k, path in enumerate(args.blocks)]
    options = {"samples": args.samples, "beam": args.beam, "grid": args.grid, **_placement_options(args)}
    if args.time_limit is not None:
        options["time_limit_s"] = args.time_limit
    with _client(args) as client:
        with _progress(str(args.tower)) as bar:
            answer = client.sequence(
                tower, blocks, order=args.order, horizon=args.horizon, objective=args.objective,
                target_height=args.target_height, step_threshold=args.threshold, budget=args.budget,
                sensor_sigma_m=args.sensor_sigma, sensor_sigma_yaw_rad=args.sensor_sigma_yaw,
                actuation_sigma_m=args.actuation_sigma, seed=args.seed, backend=args.backend, progress=bar,
                **options,
            )
    answer = {"tower": str(args.tower), **answer}
    draw = None
    if args.plot is not None:
        from .pictures import sequence_picture

        draw = functools.partial(sequence_picture, tower, answer, args.plot, title=args.tower.name)
    _emit(answer, args.json, format_sequence(answer), draw)
    return 0


def cmd_perceive(args: argparse.Namespace) -> int:
    """Detect, reconstruct and condition the tower in one image (or marker-pose file); write it as a tower file."""
    from .perception import load_camera, load_catalog, perceive

    camera, catalog = load_camera(args.camera), load_catalog(args.catalog)
    seen = perceive(args.source, camera, catalog, _perception_options(args))
    out: dict[str, Any] = {"source": str(args.source), **seen.to_dict()}
    if args.out is not None:
        tower = {"description": f"perceived from {args.source.name} by stackcause perceive", **seen.tower.to_dict()}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(tower, indent=1) + "\n")
        out["out"] = str(args.out)
    if args.plot is not None:
        from .perception.pictures import perception_picture

        out["plot"] = str(perception_picture(seen, args.plot, title=f"{args.source.name}: {seen.tower.n_blocks} blocks"))
    if args.json:
        print(json.dumps(out), flush=True)
        return 0
    print(f"{args.source}: " + seen.reconstruction.text(), flush=True)
    if "out" in out:
        print(f"  tower: {out['out']}")
    if "plot" in out:
        print(f"  picture: {out['plot']}")
    return 0


DEMO_TOWER = "offset_top.json"
DEMO_BLOCK = "block.json"


def cmd_demo(args: argparse.Namespace) -> int:
    """The tour on one tower: will it stand, where should the next block go, why did a slip topple it."""
    from stackcause.coordinator.explain import format_explanation
    from stackcause.coordinator.placement import format_placement

    from stackcause import examples

    from .geometry import settle_heights
    from .tower import Block, load_tower

    tower = load_tower(examples.path(DEMO_TOWER))
    block = json.loads(examples.path(DEMO_BLOCK).read_text())
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    if pictures_available():
        from .pictures import explanation_picture, placement_picture, stability_picture
    else:
        print(f"(no pictures: matplotlib is not installed; {PLOTS_HINT})\n", flush=True)

        def stability_picture(*_: Any, **__: Any) -> str:
            return "not drawn"

        placement_picture = explanation_picture = stability_picture
    sensor, actuation = 0.002, 0.003
    started = time.monotonic()
    where = "coordinator at " + ", ".join(args.connect) if args.connect else "an embedded farm"
    print(f"stackcause demo on {where}: examples/{DEMO_TOWER}, sensor noise {sensor * 1000:g} mm, "
          f"actuation noise {actuation * 1000:g} mm, seed {args.seed}\n", flush=True)
    with _client(args) as client:
        # 1. Will it stand? P(Y | z0, do(A = NULL)).
        with _progress("stability") as bar:
            answer = client.stability(tower, samples=args.samples, seed=args.seed, sensor_sigma_m=sensor,
                                      backend=args.backend, progress=bar)
        answer = {"tower": f"examples/{DEMO_TOWER}", **answer}
        print("1. Will the tower stand?")
        print(format_stability(answer), flush=True)
        title = f"{DEMO_TOWER}: P(stands) = {answer['p_stable']:.3f}"
        print(f"  picture: {stability_picture(tower, answer, out / '1-stability.png', title=title)}\n", flush=True)

        # 2. Where should the next block go? Threshold-centroid over a grid on the top face.
        with _progress("placement") as bar:
            placement = client.placement(tower, block, grid=9, samples_per_candidate=60, threshold=0.9,
                                         sensor_sigma_m=sensor, actuation_sigma_m=actuation, seed=args.seed,
                                         backend=args.backend, progress=bar)
        placement = {"tower": f"examples/{DEMO_TOWER}", **placement}
        print("2. Where should the next block go?")
        print(format_placement(placement), flush=True)
        print(f"  picture: {placement_picture(tower, placement, out / '2-placement.png', title=DEMO_TOWER)}\n",
              flush=True)

        # 3. A shaky gripper (sd 1.2 cm) slips: release the block further right until the physics says it falls.
        shaky = 0.012
        chosen = placement["chosen"]
        slip, released = None, None
        for slip_m in (0.015, 0.02, 0.025, 0.03, 0.035):
            pose = np.array([chosen["x"] + slip_m, chosen["y"], 0.0, *chosen["orientation"]])
            placed = Block(block.get("name", "next"), tuple(block["size"]), float(block["mass"]),
                           (0.0, 0.0, 0.0), friction=float(block.get("friction", 0.5)))
            world = tower.with_block(placed)
            poses = np.vstack([tower.poses, pose])
            world = world.with_poses(settle_heights(world.sizes, poses))
            check = client.stability(world, samples=1, seed=args.seed, backend=args.backend)
            if check["p_stable"] == 0.0:
                slip, released = slip_m, pose
                break
        if slip is None:
            print("3. No slip up to 3.5 cm toppled this tower; nothing to explain.")
        else:
            episode = {
                "name": "demo-slip",
                "description": f"the gripper released the block {slip * 100:.1f} cm right of the command",
                "tower": tower.to_dict(),
                "sensor_noise": {"sigma_x_m": sensor, "sigma_y_m": sensor},
                "actuation_noise": {"sigma_x_m": shaky, "sigma_y_m": shaky},
                "block": block,
                "action": {"x": chosen["x"], "y": chosen["y"], "yaw": chosen["yaw"]},
                "outcome": "fell",
                "evidence": {"release_pose": {"x": float(released[0]), "y": float(released[1]),
                                              "yaw": chosen["yaw"], "sigma_m": 0.0005}},
            }
            (out / "3-episode.json").write_text(json.dumps(episode, indent=1))
            with _progress("explain") as bar:
                explanation = client.explain(episode, samples=300, seed=args.seed, grid=3, backend=args.backend,
                                             progress=bar)
            print(f"3. A shaky gripper (actuation sd {shaky * 100:.1f} cm) released the block {slip * 100:.1f} cm right "
                  "of the command and the tower fell. Why?")
            print(format_explanation(explanation))
            print(f"  episode: {out / '3-episode.json'}", flush=True)
            print(f"  picture: {explanation_picture(episode, explanation, out / '3-explanation.png')}\n", flush=True)
    print(f"done in {time.monotonic() - started:.1f} s; pictures in {out}/")
    return 0


def _placement_options(args: argparse.Namespace) -> dict[str, Any]:
    """The request options `place` and `build` share, where they differ from the API's defaults."""
    options: dict[str, Any] = {}
    if args.yaws is not None:
        options["yaws"] = args.yaws
    if not args.given_standing:
        options["given_standing"] = False
    if args.physics_only:
        options["physics_only"] = True
    return options


def cmd_warm(args: argparse.Namespace) -> int:
    """List this user's warm local farms, or end them."""
    from stackcause.coordinator import warm

    running = warm.stop() if args.stop else warm.farms()
    if not running:
        print("no warm farm is running" + ("" if warm.enabled() else " (STACKCAUSE_WARM_FARM turns them off)"))
        return 0
    for farm in running:
        print(f"{'stopped' if args.stop else 'running'}: {farm['backend']}, {farm['workers']} worker(s), pid {farm['pid']}, "
              f"{farm['endpoint']}")
    if not args.stop:
        print(f"each ends itself after {warm.idle_seconds():g} s unused; stackcause warm --stop ends them now")
    return 0


def cmd_examples(args: argparse.Namespace) -> int:
    """List the shipped examples, or copy them into a folder."""
    from stackcause import examples

    if args.copy is not None:
        copied = examples.copy_to(args.copy, overwrite=args.force)
        print(f"copied {len(copied)} example files to {args.copy}/; try:\n"
              f"  stackcause predict {args.copy / 'tower5.json'} --sensor-sigma 0.003\n"
              f"  stackcause place {args.copy / 'offset_top.json'} --block {args.copy / 'block.json'} "
              "--sensor-sigma 0.002 --actuation-sigma 0.003\n"
              f"  stackcause explain {args.copy / 'episode_toy.json'}")
        return 0
    print(f"examples shipped with stackcause {__version__} (in {examples.folder()}):")
    for entry in examples.catalogue():
        n = entry["blocks"]
        what = entry["kind"] + (f", {n} block{'s' if n != 1 else ''}" if n else "")
        print(f"  {entry['name']:24s} {what:20s} {entry['description']}".rstrip())
    print("copy them with: stackcause examples --copy DIR")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """The sequential stacking task against a world backend; see evaluation/ (stackcause.evaluation)."""
    import dataclasses
    import math

    from stackcause import evaluation as ev

    from .backends import create_backend

    try:
        lo, _, hi = args.blocks.partition("..")
        blocks = (int(lo), int(hi or lo))
        margin = None
        if args.margin is not None:
            m_lo, _, m_hi = args.margin.partition("..")
            margin = (float(m_lo), float(m_hi or m_lo))
        p_lo, _, p_hi = args.predict_margin.partition("..")
        cfg = ev.EvalConfig(
            offset_m=args.offset, margin_m=margin,
            episodes=args.episodes, blocks=blocks, place=args.place, sensor_sigma_m=args.sensor_sigma,
            actuation_sigma_m=args.actuation_sigma, model_backend=args.model_backend or args.backend or "mujoco",
            world_backend=args.world_backend, strategies=tuple(args.strategy or ev.STRATEGIES), seed=args.seed,
            grid=args.grid, samples_per_candidate=args.samples_per_candidate, threshold=args.threshold,
            given_standing=args.given_standing, predict_towers=args.predict_towers,
            predict_margin_m=(float(p_lo), float(p_hi or p_lo)), predict_samples=args.predict_samples,
            **_evaluation_mismatch(args),
        )
    except ValueError as exc:
        raise StackcauseError(f"evaluate: {exc}", field="evaluate") from None
    args.backend = cfg.model_backend  # the embedded farm's workers run the model's backend
    args.extra_backends = [b for b in dict.fromkeys(cfg.ensemble) if b != cfg.model_backend]
    if args.report is not None and not pictures_available():
        raise StackcauseError(f"--report draws plots with matplotlib, which is not installed; {PLOTS_HINT}",
                              field="report")
    sweep_points = (args.sweep if args.sweep is not None else [0.001, 0.003, 0.006, 0.01]) if args.report else []
    axis = "sensor_sigma_m" if args.sweep_sensor else "actuation_sigma_m"
    sweep_points = [x for x in sweep_points if not math.isclose(x, getattr(cfg, axis))]
    prediction_points = [x for x in (args.predict_sweep or []) if not math.isclose(x, cfg.sensor_sigma_m)] \
        if args.report and cfg.predict_towers else []
    clock = WorkEstimate()
    clock.add("stability predictions", cfg.predict_towers * (1 + len(prediction_points)))
    clock.add("episode runs", len(cfg.strategies) * (cfg.episodes + len(sweep_points) * (args.sweep_episodes or cfg.episodes)))
    say = (lambda line: print(line, file=sys.stderr, flush=True)) if not args.json else (lambda line: None)
    say(f"evaluate: {clock.summary()} (each episode run places up to {cfg.place} blocks); "
        "how long it takes is said after the first episode run"
        + (f"; report in {args.report}/" if args.report else ""))
    log = _evaluation_log(clock, say)
    quiet = _evaluation_log(clock, lambda line: None, say_eta=say)
    with create_backend(cfg.world_backend) as backend, _client(args) as client:
        world = ev.World.for_config(backend, cfg)
        clock.start("stability predictions" if cfg.predict_towers else "episode runs", time.monotonic())
        results = ev.run_evaluation(cfg, client, world, examples=args.examples if args.report else 0, log=log)
        sweep: list[dict[str, Any]] = []
        prediction_sweep: list[dict[str, Any]] = []
        if args.report is not None:
            for sigma in (args.sweep if args.sweep is not None else [0.001, 0.003, 0.006, 0.01]):
                if math.isclose(sigma, getattr(cfg, axis)):
                    sweep.append(results)  # the main run is this point (all its episodes)
                    continue
                point = dataclasses.replace(cfg, episodes=args.sweep_episodes or cfg.episodes, predict_towers=0,
                                            **{axis: sigma})
                say(f"sweep: {axis} = {sigma:g}")
                sweep.append(ev.run_evaluation(point, client, ev.World.for_config(backend, point), log=quiet))
            for sigma in prediction_points:
                say(f"prediction sweep: sensor_sigma_m = {sigma:g}")
                point = dataclasses.replace(cfg, sensor_sigma_m=sigma)
                predictions = ev.run_predictions(point, client, ev.World.for_config(backend, point), log=quiet)
                prediction_sweep.append({"sensor_sigma_m": sigma, "metrics": ev.prediction_metrics(predictions)})
    if args.report is not None:
        command = "stackcause evaluate " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else None
        path = ev.write_report(results, args.report, sweep, sweep_axis=axis, examples=args.examples,
                               prediction_sweep=prediction_sweep,
                               title=f"Evaluation: model {cfg.model_backend}, world {cfg.world_backend}", command=command)
        results["report"] = str(path)
    if args.json:
        print(json.dumps(ev.strip_answers(results)), flush=True)
    else:
        print(ev.format_results(results), flush=True)
        if "report" in results:
            print(f"report: {results['report']}")
    return 0


def _evaluation_mismatch(args: argparse.Namespace) -> dict[str, Any]:
    """The evaluate flags of issue 16: mismatch conditions, the model's prior and physical uncertainty,
    ensembles and the predictions' baselines, as EvalConfig fields."""
    physical = tuple((name, value) for name, value in (("mass_rel_sigma", args.model_mass_sigma),
                                                       ("friction_rel_sigma", args.model_friction_sigma),
                                                       ("com_sigma_m", args.model_com_sigma)) if value)
    return dict(model_sensor_scale=args.model_sensor_scale, perception_bias_m=args.perception_bias,
                yaw_offset_rad=args.yaw_offset,
                world_mass_error=args.world_mass_error, world_friction_error=args.world_friction_error,
                model_prior=args.model_prior, prior_towers=args.prior_towers, calibration_towers=args.prior_towers,
                model_physical=physical,
                ensemble=tuple(args.ensemble or ()), predict_baselines=args.predict_baselines)


def _add_evaluation_mismatch_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model mismatch, priors, ensembles (docs/evaluation.md)")
    g.add_argument("--yaw-offset", type=float, default=0.05, metavar="RAD",
                   help="initial towers: each block's yaw uniform in +-RAD (default 0.05; 0.8: yawed supports, "
                        "wedge-shaped safe regions where the threshold-centroid and argmax part)")
    g.add_argument("--model-sensor-scale", type=float, default=1.0, metavar="X",
                   help="the model is told the sensor sigma times X (0.5, 2: mis-specified noise; default 1)")
    g.add_argument("--perception-bias", type=float, default=0.0, metavar="METRES",
                   help="biased perception: block k observed k x METRES further along +x (default 0)")
    g.add_argument("--world-mass-error", type=float, default=0.0, metavar="E",
                   help="the world's masses: each block's x (1 + U(-E, E)), unknown to the model (default 0)")
    g.add_argument("--world-friction-error", type=float, default=0.0, metavar="E",
                   help="the world's frictions likewise (default 0)")
    g.add_argument("--model-prior", choices=("flat", "learned"), default="flat",
                   help="the model's prior over the true tower in predictions: flat, or learned from "
                        "--prior-towers observed towers of the population (default flat)")
    g.add_argument("--prior-towers", type=int, default=100, metavar="N",
                   help="towers the prior is learned from, and the calibrated rule fitted on (default 100)")
    g.add_argument("--model-mass-sigma", type=float, default=0.0, metavar="S",
                   help="predictions: the model's log-normal mass uncertainty per block (default 0)")
    g.add_argument("--model-friction-sigma", type=float, default=0.0, metavar="S",
                   help="predictions: the model's log-normal friction uncertainty per block (default 0)")
    g.add_argument("--model-com-sigma", type=float, default=0.0, metavar="METRES",
                   help="predictions: the model's centre-of-mass uncertainty per block (default 0)")
    g.add_argument("--ensemble", nargs="+", default=None, metavar="BACKEND",
                   help="predictions on each of these backends on the same samples (e.g. mujoco pybullet)")
    g.add_argument("--no-predict-baselines", dest="predict_baselines", action="store_false",
                   help="skip the Bayes limit, the static rule on the belief and the calibrated static rule")


def _evaluation_log(clock: "WorkEstimate", say: Callable[[str], None],
                    say_eta: Callable[[str], None] | None = None) -> Callable[[str], None]:
    """The evaluation's progress lines, counted into ``clock``, each episode run's line with the time left."""
    def log(line: str) -> None:
        now = time.monotonic()
        eta = ""
        if line.startswith("prediction:"):  # "k/N towers", said every tenth tower
            clock.advance("stability predictions", 10, now)
        elif line.startswith("episode"):
            clock.advance("episode runs", 1, now)
            left = clock.remaining_s()
            if left is not None:
                eta = f"  [about {format_duration(left)} left]"
        say(line + eta)
        if say_eta is not None and eta and clock.phases["episode runs"].done % 10 == 0:
            say_eta(f"  {clock.phases['episode runs'].done} episode runs done{eta}")

    return log


def format_stability(answer: dict[str, Any]) -> str:
    head = answer.get("tower", "tower")
    if answer.get("deterministic"):
        verdict = "stands" if answer["p_stable"] == 1.0 else "falls"
        lines = [
            f"{head}: P(stands) = {answer['p_stable']:.0f}, it {verdict}: deterministic (no noise; one rollout of the "
            f"observed tower, {answer['backend']}, {answer.get('elapsed_s', 0):.2f} s)",
            "  give --sensor-sigma METRES (your sensor's noise) for the probability under an uncertain observation",
        ]
    else:
        lo, hi = answer["ci"]
        lines = [
            f"{head}: P(stands) = {answer['p_stable']:.3f}  95% CI [{lo:.3f}, {hi:.3f}]"
            f"  ({answer['samples']} samples, {answer['backend']}, seed {answer['seed']}, "
            f"{answer.get('elapsed_s', 0):.2f} s)"
        ]
    risky = sorted((b for b in answer["blocks"] if b["p_fell"] > 0), key=lambda b: -b["p_fell"])[:3]
    if risky:
        lines.append("  most likely to fall: " + ", ".join(f"{b['name']} {b['p_fell']:.2f}" for b in risky))
    return "\n".join(lines)


_STOP = threading.Event()


def _catch_stop_signals() -> None:
    """SIGINT/SIGTERM end a long-running command cleanly, even during start-up."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: _STOP.set())


def _stop_when_gone(pid: int) -> None:
    """Stop this command when process ``pid`` ends, so no worker outlives a killed embedded farm."""
    import os

    def watch() -> None:
        while not _STOP.wait(1.0):
            if os.getppid() != pid:
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    _STOP.set()

    threading.Thread(target=watch, name="stackcause-parent-watch", daemon=True).start()


def _wait_for_signal() -> None:
    while not _STOP.wait(0.5):
        pass


@contextlib.contextmanager
def _naming(config: Path | None) -> Iterator[None]:
    """An error about a setting that came from the TOML file ``config`` names that file."""
    try:
        yield
    except StackcauseError as exc:
        if config is None or "file" in exc.details:
            raise
        raise type(exc)(exc.message, field=exc.field, **{**exc.details, "file": str(config)}) from None


def cmd_worker(args: argparse.Namespace) -> int:
    _catch_stop_signals()

    from stackcause.workers.worker import Worker

    from .backends import require_backend

    conf = configfile.load_worker_config(args.config)
    backend = args.backend or conf.backend
    threads = args.threads if args.threads is not None else conf.threads
    if threads < 1:
        raise StackcauseError(f"must be at least 1, got {threads}", field="threads")
    connect = args.connect or conf.connect
    listen = args.listen or conf.listen
    require_backend(backend)  # an unknown name or a missing engine: say so before joining the farm
    with _naming(args.config):
        zconf = configfile.zenoh_config(conf.zenoh_config, mode=conf.mode, listen=listen, connect=connect,
                                        lease_ms=conf.lease_ms, shared_memory=conf.shared_memory, overrides=conf.zenoh)
        session = open_checked(zconf, conf.zenoh_config)
    with session:
        worker = Worker(session, backend, threads=threads, backend_options=conf.backend_options,
                        name=args.name or conf.name).start()
        print(f"worker {worker.worker_id}: backend {backend}, {threads} thread(s)", file=sys.stderr, flush=True)
        if args.parent_pid is not None:
            _stop_when_gone(args.parent_pid)
        try:
            _wait_for_signal()
        finally:
            worker.close()
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    _catch_stop_signals()

    from stackcause.coordinator.service import CoordinatorService

    from .backends import default_registry

    conf = configfile.load_coordinator_config(args.config, default_backend=args.backend)
    default_registry().get(conf.coordinator.dispatch.default_backend)  # an unknown name: say so now
    listen = args.listen or conf.listen
    connect = args.connect or conf.connect
    if not listen and not connect:
        listen = [DEFAULT_ROUTER_LISTEN]
    with _naming(args.config):
        zconf = configfile.zenoh_config(conf.zenoh_config, mode=conf.mode, listen=listen, connect=connect,
                                        shared_memory=conf.shared_memory, overrides=conf.zenoh)
        session = open_checked(zconf, conf.zenoh_config)
    ros_config = _ros_config(args) if args.ros else None
    # This process is the coordinator alone: hand the GIL between its threads every 1 ms instead of 5, so a thread
    # busy refusing a flood of requests delays the engine thread (status, other clients) by less.
    sys.setswitchinterval(0.001)
    with session:
        service = CoordinatorService(session, conf.coordinator).start()
        where = ", ".join(listen or connect)
        if listen and all("127.0.0.1" in e or "localhost" in e or e.startswith("unixsock") for e in listen):
            where += " (loopback only)"
        print(f"coordinator serving stackcause/api/v1 on {where} (default backend "
              f"{conf.coordinator.dispatch.default_backend})", file=sys.stderr, flush=True)
        shell = _start_ros_shell(session, ros_config) if ros_config is not None else None
        try:
            _wait_for_signal()
        finally:
            if shell is not None:
                shell.close()
            service.close()
    return 0


def _start_ros_shell(session: Any, config: Any) -> Any:
    from stackcause.ros.shell import RosShell

    shell = RosShell(session, config).start()
    print(f"ROS 2 node {shell.node_fq_name} (domain {config.domain_id}) serving: {', '.join(sorted(shell.endpoints))}",
          file=sys.stderr, flush=True)
    return shell


def cmd_ros(args: argparse.Namespace) -> int:
    """The ROS shell on its own: a Zenoh client of the router the robots and the coordinator share."""
    _catch_stop_signals()
    import zenoh

    from .zenoh_config import make_config

    config = _ros_config(args)
    with zenoh.open(make_config(mode="client", connect=args.connect, config_file=args.zenoh_config)) as session:
        shell = _start_ros_shell(session, config)
        try:
            _wait_for_signal()
        finally:
            shell.close()
    return 0


DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"


def router_config(config_file: Path | None, listen: list[str]) -> tuple[Any, dict[str, Any] | None, list[str], str]:
    """The router's zenoh config with the per-identity access control added (stackcause/acl.py).

    Returns the config, the access control (None if off), the endpoints and a line saying where it listens."""
    from . import acl
    from .zenoh_config import check_files, make_config

    if not listen and config_file is None:
        listen = [DEFAULT_ROUTER_LISTEN]
    conf = make_config(mode="router", listen=listen, config_file=config_file)
    check_files(conf, config_file)  # a missing certificate or password file is named, with the file that names it
    endpoints = listen or json.loads(conf.get_json("listen/endpoints"))
    access = json.loads(conf.get_json("access_control")) if config_file is not None else None
    if access is not None and access.get("enabled"):
        dictionary = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
        if dictionary:
            try:
                users = acl.users_of(dictionary)
            except OSError as exc:
                raise StackcauseError(f"cannot read the router's password file {dictionary}: {exc.strerror}",
                                      field="dictionary_file") from None
            access = acl.expand_access_control(access, users)
            conf.insert_json5("access_control", json.dumps(access))
    else:
        access = None
    loopback = all(("127.0.0.1" in e or "[::1]" in e or "localhost" in e or e.startswith("unixsock"))
                   for e in endpoints)
    where = ", ".join(endpoints)
    if loopback:
        where += " (loopback only: other machines cannot connect; to serve them, pass --listen tcp/0.0.0.0:7447 " \
                 "or better a --config with TLS and access control, deploy/README.md)"
    elif access is None:
        where += " (WARNING: reachable from other machines without access control; see deploy/README.md)"
    return conf, access, endpoints, where


def cmd_router(args: argparse.Namespace) -> int:
    from . import acl
    from .zenoh_config import open_checked

    conf, access, endpoints, where = router_config(args.config, list(args.listen))
    if args.print_acl:
        print(json.dumps(access, indent=2) if access is not None else "null")
        return 0
    _catch_stop_signals()
    with open_checked(conf, args.config):
        print(f"zenoh router listening on {where}", file=sys.stderr, flush=True)
        if access is not None:
            names = acl.identities(u for s in access.get("subjects", []) for u in s.get("usernames", []))
            print(f"access control: {len(names['workers'])} worker machine(s) ({', '.join(names['workers']) or '-'}), "
                  f"{len(names['clients'])} named client(s)", file=sys.stderr, flush=True)
        _wait_for_signal()
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from .client import Client

    with Client(args.connect, config_file=args.zenoh_config, timeout_s=10.0, reconnect_s=3.0) as client:
        status = client.status()
    if args.json:
        print(json.dumps(status))
        return 0
    print(f"workers: {len(status['workers'])}   jobs in flight: {status['jobs_in_flight']}   "
          f"queries: {status['queries_active']}/{status['queries_limit']}   "
          f"rollouts/s (10 s): {status['rollouts_per_s']:.0f}   default backend: {status['default_backend']}")
    for backend, info in sorted(status["backends"].items()):
        print(f"  {backend}: {info['workers']} worker(s), capacity {info['capacity']}")
    for w in status["workers"]:
        flag = ""
        if w.get("convicted"):
            flag = f"  CONVICTED: {w.get('reason', '')}"
        elif w.get("reason"):
            flag = f"  quarantined {w.get('quarantined_for_s', 0):g} s: {w['reason']}"
        elif w["quarantined"]:
            flag = "  (cooling down)"
        print(f"    {w['id']}  {w['backend']}  capacity {w['capacity']}  in flight {w['jobs_in_flight']}  "
              f"done {w['jobs_done']} jobs / {w['rollouts_done']} rollouts{flag}")
    v = status.get("verification")
    if v:
        print(f"verification: {v['fraction']:.0%} of jobs re-run ({v['compare']}); {v['jobs_verified']} verified, "
              f"{v['mismatches']} mismatches, {v['workers_convicted']} worker(s) convicted, {v['plans_rebuilt']} "
              f"plan(s) rebuilt; {status.get('forged_replies', 0)} forged replies ignored")
    for c in status.get("clients", []):
        print(f"  client {c['client']}: {c['queries_active']} quer(ies) running, {c['rollouts_given']} rollouts given")
    if status["recent_errors"]:
        print("recent errors:")
        for e in status["recent_errors"][-10:]:
            print(f"  {e['code']}: {e['message']}")
    return 0


def cmd_backends(args: argparse.Namespace) -> int:
    from .backends import default_registry

    registry = default_registry()
    for name in registry.names():
        bt = registry.get(name)
        state = "available" if bt.available() else f"not installed ({bt.install_hint})"
        print(f"{name:10s} {state}  {bt.summary}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
