"""A library user's first hour: names, defaults, messages, hints, pictures, examples (issue 14).

What crosses processes is tested with real processes: the CLI as a subprocess, real worker processes, a real
wheel installed into a fresh venv and run from a folder that holds its own ``plugins/`` and ``workers/``.
"""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import venv
from pathlib import Path

import numpy as np
import pytest

from stackcause import Client, defaults, examples
from stackcause.backends import require_backend
from stackcause.cli import _emit, build_parser, format_stability
from stackcause.config import load_coordinator_config, load_worker_config
from stackcause.coordinator.embedded import EmbeddedFarm
from stackcause.coordinator.requests import Limits, parse_stability
from stackcause.errors import (
    FarmError,
    InvalidInput,
    InvalidTower,
    LimitExceeded,
    NoWorkers,
    UnknownBackend,
)
from stackcause.eta import WorkEstimate, format_duration
from stackcause.tower import MAX_BLOCKS, load_tower, parse_block, parse_tower
from stackcause.zenoh_config import free_tcp_endpoint, zenoh_error_text

from .towers import aligned

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
CUBE = {"name": "a", "size": [0.05, 0.05, 0.05], "mass": 0.1, "position": [0, 0, 0.025]}


def stackcause(*args: str, cwd: Path | None = None, env: dict[str, str] | None = None,
               timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """The installed ``stackcause`` command, as a user runs it."""
    return subprocess.run([str(BIN / "stackcause"), *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def assert_clean_error(proc: subprocess.CompletedProcess[str], *needles: str) -> None:
    """Exit 1 with one ``stackcause: error:`` message naming ``needles``; no traceback, no engine source path."""
    assert proc.returncode == 1, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and ".rs:" not in proc.stderr, proc.stderr
    assert "stackcause: error:" in proc.stderr, proc.stderr
    for needle in needles:
        assert needle in proc.stderr, (needle, proc.stderr)


# -- one set of defaults -----------------------------------------------------------------------------------


def _cli_defaults(command: str, *required: str) -> dict[str, object]:
    return vars(build_parser().parse_args([command, *required]))


def test_the_cli_the_client_and_the_api_share_one_set_of_defaults(tmp_path):
    from stackcause.coordinator.explain import parse_explain
    from stackcause.coordinator.placement import parse_placement

    predict = _cli_defaults("predict", "t.json")
    place = _cli_defaults("place", "t.json", "--block", "b.json")
    explain = _cli_defaults("explain", "e.json")
    stability_kw = inspect.signature(Client.stability).parameters
    placement_kw = inspect.signature(Client.placement).parameters
    explain_kw = inspect.signature(Client.explain).parameters
    tower = aligned(2).to_dict()
    api_stability = parse_stability({"tower": tower}, Limits())
    api_place = parse_placement({"tower": tower, "block": {"size": [0.05] * 3, "mass": 0.1},
                                 "sensor_noise": {"sigma_x_m": 0.001}}, Limits())
    episode = json.loads((REPO / "examples/episode_toy.json").read_text())
    api_explain = parse_explain({"episode": episode}, Limits())

    assert predict["samples"] == stability_kw["samples"].default == api_stability.samples == defaults.SAMPLES
    assert predict["seed"] == stability_kw["seed"].default == api_stability.seed == defaults.SEED
    assert predict["sensor_sigma"] == stability_kw["sensor_sigma_m"].default == api_stability.sensor_noise.sigma_x_m \
        == defaults.SENSOR_SIGMA_M == 0.0
    assert place["sensor_sigma"] == placement_kw["sensor_sigma_m"].default == defaults.SENSOR_SIGMA_M
    assert place["actuation_sigma"] == placement_kw["actuation_sigma_m"].default == defaults.ACTUATION_SIGMA_M == 0.0
    assert place["grid"] == placement_kw["grid"].default == api_place.grid == defaults.GRID
    assert place["threshold"] == placement_kw["threshold"].default == api_place.threshold == defaults.THRESHOLD
    assert place["samples_per_candidate"] == placement_kw["samples_per_candidate"].default \
        == api_place.samples_per_candidate == defaults.SAMPLES_PER_CANDIDATE
    assert place["strategy"] == placement_kw["strategy"].default == api_place.strategy == defaults.STRATEGY
    assert place["given_standing"] is api_place.given_standing is defaults.GIVEN_STANDING
    assert explain["samples"] == explain_kw["samples"].default == api_explain.samples == defaults.EXPLAIN_SAMPLES
    assert predict["timeout"] == inspect.signature(Client).parameters["timeout_s"].default == defaults.TIMEOUT_S
    assert parse_stability({"tower": tower}, Limits()).backend is None  # the coordinator's default: defaults.BACKEND
    docs = (REPO / "docs/api.md").read_text()
    assert "## Defaults" in docs and "deterministic" in docs


def test_a_query_without_noise_is_one_rollout_with_no_interval():
    from stackcause.coordinator.placement import make_placement_plan, parse_placement
    from stackcause.coordinator.plans import StabilityPlan

    plan = StabilityPlan(parse_stability({"tower": aligned(2).to_dict(), "samples": 500}, Limits()))
    step = plan.start()
    assert sum(job.rollouts for job in step.jobs) == 1
    request = parse_placement({"tower": aligned(2).to_dict(), "block": {"size": [0.05] * 3, "mass": 0.1},
                               "samples_per_candidate": 80}, Limits())
    assert request.deterministic and request.samples_per_candidate == 1
    noisy = parse_placement({"tower": aligned(2).to_dict(), "block": {"size": [0.05] * 3, "mass": 0.1},
                             "actuation_noise": {"sigma_x_m": 0.003}}, Limits())
    assert not noisy.deterministic and noisy.samples_per_candidate == defaults.SAMPLES_PER_CANDIDATE
    assert make_placement_plan(request) is not None
    text = format_stability({"tower": "t.json", "p_stable": 1.0, "ci": [1.0, 1.0], "deterministic": True,
                             "samples": 1, "backend": "mujoco", "seed": 0, "blocks": []})
    assert "deterministic (no noise" in text and "CI" not in text


# -- fail fast, say why -----------------------------------------------------------------------------------


def test_an_unknown_backend_is_refused_before_any_worker_starts():
    with pytest.raises(UnknownBackend, match="no backend named 'nosuch'; known backends: mujoco, pybullet"):
        EmbeddedFarm(workers=1, backend="nosuch").__enter__()
    assert require_backend("mujoco").name == "mujoco"


@pytest.mark.farm
def test_a_worker_that_fails_to_start_shows_its_own_error():
    farm = EmbeddedFarm(workers=1, backend="mujoco", worker_args=("--threads", "0"), start_timeout_s=60)
    with pytest.raises(FarmError) as info:
        farm.__enter__()
    message = str(info.value)
    assert "exited during start-up (exit code 1)" in message
    assert "threads: must be at least 1, got 0" in message  # the worker's own stderr
    assert farm.processes == [] and farm.session is None


@pytest.mark.farm
def test_with_a_coordinator_an_unknown_backend_is_unknown_backend_and_a_known_one_without_workers_no_workers():
    with EmbeddedFarm(workers=1, backend="mujoco") as farm, Client(farm.endpoint, timeout_s=60) as client:
        tower = aligned(2)
        with pytest.raises(UnknownBackend, match="no backend named 'nosuch'"):
            client.stability(tower, backend="nosuch")
        with pytest.raises(NoWorkers, match="no live worker runs backend 'pybullet'"):
            client.stability(tower, backend="pybullet")
        answer = client.stability(tower)  # and it keeps serving
        assert answer["deterministic"] and answer["samples"] == 1 and answer["ci"] == [1.0, 1.0]


def _without_mujoco(tmp_path: Path) -> dict[str, str]:
    """An environment in which the ``mujoco`` module is not importable (as after a base install)."""
    hide = tmp_path / "hide"
    hide.mkdir()
    (hide / "sitecustomize.py").write_text("import sys\nsys.modules['mujoco'] = None\n")
    return {**os.environ, "PYTHONPATH": str(hide)}


def test_an_uninstalled_engine_says_what_to_install_at_once(tmp_path):
    env = _without_mujoco(tmp_path)
    proc = stackcause("predict", str(REPO / "examples/tower5.json"), "--workers", "1", env=env)
    assert_clean_error(proc, "backend: backend 'mujoco' needs the Python module 'mujoco'",
                       "pip install 'stackcause[mujoco]'")
    listing = stackcause("backends", env=env)
    assert listing.returncode == 0 and "not installed (install it with: pip install 'stackcause[mujoco]')" \
        in listing.stdout
    worker = stackcause("worker", "--connect", free_tcp_endpoint(), env=env)
    assert_clean_error(worker, "pip install 'stackcause[mujoco]'")


def test_cli_file_and_endpoint_mistakes_are_one_line_each(tmp_path):
    good = REPO / "examples/tower5.json"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"blocks": [{**CUBE, "size": [5, 5, 5], "position": [0, 0, 2.5]}]}))
    assert_clean_error(stackcause("predict", str(good), str(bad)), f"{bad}: tower.blocks[0].size:", "centimetres")
    assert_clean_error(stackcause("place", str(good), "--block", str(tmp_path / "missing.json")),
                       "block: cannot read", "missing.json")
    (tmp_path / "broken.json").write_text("{")
    assert_clean_error(stackcause("explain", str(tmp_path / "broken.json")), "not valid JSON")
    assert_clean_error(stackcause("predict", "tower5.json", cwd=tmp_path), "stackcause examples --copy DIR")
    unreachable = stackcause("status", "--connect", free_tcp_endpoint(), timeout=60)
    assert_clean_error(unreachable, "cannot reach a coordinator at tcp/127.0.0.1:")
    assert_clean_error(stackcause("serve", "--backend", "nosuch", "--listen", free_tcp_endpoint()),
                       "no backend named 'nosuch'")


def test_config_files_are_checked_by_type_naming_file_key_and_type(tmp_path):
    cases = {
        'threads = "2"\n': ("threads", "expected int, got str"),
        'connect = "tcp/10.0.0.1:7447"\n': ("connect", 'write a list: connect = ["tcp/10.0.0.1:7447"]'),
        'connect = ["10.0.0.1:7447"]\n': ("connect[0]", "PROTOCOL/ADDRESS"),
        'connect = ["tcp/a:1", 3]\n': ("connect[1]", "expected str, got int"),
        'mode = "server"\n': ("mode", "invalid enum value 'server'"),
        "lease_ms = 2.5\n": ("lease_ms", "expected int | null, got float"),
        "threads = 0\n": ("threads", "must be at least 1"),
    }
    for text, (key, expected) in cases.items():
        path = tmp_path / "worker.toml"
        path.write_text(text)
        with pytest.raises(InvalidInput) as info:
            load_worker_config(path)
        assert info.value.field == key and info.value.details["file"] == str(path), (text, info.value)
        assert expected in info.value.message, (text, info.value.message)
        assert str(info.value).startswith(f"{path}: {key}: ")
    coordinator = {
        '[dispatch]\njob_timeout_s = "20"\n': ("dispatch.job_timeout_s", "expected float, got str"),
        "[limits]\nmax_samples = 1.5\n": ("limits.max_samples", "expected int, got float"),
        "[limits]\nmax_blocks = 64\n": ("limits.max_blocks", f"limit of {MAX_BLOCKS} blocks"),
        "dispatch = 3\n": ("dispatch", "must be a table"),
        'job_rollouts = "25"\n': ("job_rollouts", "expected int, got str"),
    }
    for text, (key, expected) in coordinator.items():
        path = tmp_path / "coordinator.toml"
        path.write_text(text)
        with pytest.raises(InvalidInput) as info:
            load_coordinator_config(path)
        assert info.value.field == key and info.value.details["file"] == str(path), (text, info.value)
        assert expected in info.value.message, (text, info.value.message)
    ok = tmp_path / "ok.toml"
    ok.write_text("[dispatch]\njob_timeout_s = 20\n[limits]\nmax_samples = 100\n")
    conf = load_coordinator_config(ok)
    assert conf.coordinator.dispatch.job_timeout_s == 20.0 and conf.coordinator.limits.max_samples == 100
    # the command line: one line naming the file and the key
    bad = tmp_path / "worker.toml"
    bad.write_text('threads = "2"\n')
    assert_clean_error(stackcause("worker", "--config", str(bad)), f"{bad}: threads: expected int, got str")


def test_missing_certificates_are_named_before_the_session_opens(tmp_path):
    router = tmp_path / "router.json5"
    text = (REPO / "deploy/router.json5").read_text().replace("/etc/stackcause", str(tmp_path / "etc"))
    router.write_text(text)
    proc = stackcause("router", "--config", str(router))
    assert_clean_error(proc, str(router), "root_ca_certificate", str(tmp_path / "etc/certs/ca.pem"),
                       "deploy/make-dev-ca.sh")
    worker = stackcause("worker", "--config", str(REPO / "deploy/worker-tls.toml"))
    assert_clean_error(worker, "worker-tls.toml", "certificate", "make-dev-ca.sh")
    client = stackcause("status", "--connect", "tls/127.0.0.1:1", "--zenoh-config", str(REPO / "deploy/client.json5"))
    assert_clean_error(client, "client.json5", "/etc/stackcause/certs/")
    (tmp_path / "bad.json5").write_text("{mode: peer")
    assert_clean_error(stackcause("status", "--connect", "tcp/127.0.0.1:1", "--zenoh-config",
                                  str(tmp_path / "bad.json5")), "not a valid zenoh JSON5 config")


def test_zenoh_messages_lose_the_engine_source_path():
    class ZError(Exception):
        pass

    text = zenoh_error_text(ZError("Unable to connect to any of [tcp/127.0.0.1:1]!  at "
                                   "/root/.cargo/git/checkouts/zenoh-9c5/cc83980/zenoh/src/net/runtime/orchestrator.rs:447."))
    assert text == "Unable to connect to any of [tcp/127.0.0.1:1]!"


# -- units, quaternions, the block limit ------------------------------------------------------------------


def test_sizes_in_centimetres_or_millimetres_and_masses_in_grams_get_a_unit_hint():
    with pytest.raises(InvalidTower) as info:
        parse_block({**CUBE, "size": [5, 5, 5]}, field="b")
    assert info.value.field == "b.size" and "did you give centimetres?" in info.value.message
    assert "[0.05, 0.05, 0.05]" in info.value.message and "lighter than air" in info.value.message
    with pytest.raises(InvalidTower) as info:
        parse_block({**CUBE, "mass": 100}, field="b")
    assert info.value.field == "b.mass" and "did you give grams?" in info.value.message and "0.1" in info.value.message
    with pytest.raises(InvalidTower) as info:
        parse_block({**CUBE, "size": [5, 5, 5], "mass": 100}, field="b")  # cm and g: still lighter than air in SI
    assert "did you give centimetres?" in info.value.message and "in grams is 0.1" in info.value.message
    with pytest.raises(InvalidTower, match=r"read as centimetres 0.5 or as millimetres 0.05 m"):
        parse_block({**CUBE, "size": [50, 50, 50]}, field="b")
    for size, mass in (([0.05] * 3, 0.1), ([0.05] * 3, 0.003), ([0.02, 0.02, 0.02], 0.15), ([0.3, 0.2, 0.02], 1.0)):
        parse_block({**CUBE, "size": size, "mass": mass})  # wood, foam, steel, a plank: plausible, accepted


def test_a_scalar_first_quaternion_gets_an_order_hint():
    yaw = np.radians(30.0)
    wxyz = [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]
    # an observed block (conditioning refuses the tilt) and a commanded one (the parser does)
    with pytest.raises(InvalidTower) as observed:
        parse_tower({"blocks": [{**CUBE, "orientation": wxyz}]})
    with pytest.raises(InvalidTower) as commanded:
        parse_block({"size": CUBE["size"], "mass": 0.1, "orientation": wxyz}, field="block", require_position=False)
    for info in (observed, commanded):
        message = info.value.message
        assert "tilted" in message and "[x, y, z, w] (scalar last)" in message, message
        assert "a yaw of 30.0 degrees" in message and "[0, 0, 0.2588, 0.9659]" in message, message
    tower = parse_tower({"blocks": [{**CUBE, "orientation": [0, 0, 0.2588, 0.9659]}]})
    assert tower.blocks[0].orientation_xyzw[3] == pytest.approx(0.9659, abs=1e-3)
    with pytest.raises(InvalidTower) as info:  # tilted in both orders: no hint
        parse_tower({"blocks": [{**CUBE, "orientation": [0.2, 0.2, 0.0, 0.9592]}]})
    assert "scalar last" not in info.value.message


def test_one_block_limit_in_the_schema_the_parser_and_the_coordinator():
    schema = json.loads((REPO / "stackcause/schema/tower.schema.json").read_text())
    assert schema["properties"]["blocks"]["maxItems"] == MAX_BLOCKS == Limits().max_blocks == 32
    blocks = [{"name": f"b{k}", "size": [0.05] * 3, "mass": 0.1, "position": [0, 0, 0.025 + 0.05 * k]}
              for k in range(MAX_BLOCKS + 1)]
    assert parse_tower({"blocks": blocks[:MAX_BLOCKS]}).n_blocks == MAX_BLOCKS
    with pytest.raises(LimitExceeded) as info:
        parse_tower({"blocks": blocks})
    assert info.value.field == "tower.blocks" and info.value.details["limit"] == MAX_BLOCKS
    with pytest.raises(InvalidInput, match="over the tower format's limit"):
        Limits(max_blocks=MAX_BLOCKS + 1)


def test_the_failing_tower_file_is_named(tmp_path):
    bad = tmp_path / "second.json"
    bad.write_text(json.dumps({"blocks": [{**CUBE, "mass": -1}]}))
    with pytest.raises(InvalidTower) as info:
        load_tower(bad)
    assert info.value.details["file"] == str(bad) and str(info.value).startswith(f"{bad}: tower.blocks[0].mass: ")


# -- pictures ------------------------------------------------------------------------------------------------


def test_blocks_are_drawn_in_the_colours_their_names_give_and_a_legend_names_the_rest(tmp_path):
    pytest.importorskip("matplotlib")
    from matplotlib import colors

    from stackcause.pictures import _pyplot, block_colours, draw_tower, name_colour, placement_picture

    assert [name_colour(n) for n in ("red", "Light Blue", "green_2", "block-yellow", "base", "b", "1")] == \
        ["red", "lightblue", "green", "yellow", None, None, None]
    named, all_named = block_colours(["red", "green", "blue"])
    assert named == ["red", "green", "blue"] and all_named
    mixed, all_named = block_colours(["red", "base", "top"])
    assert not all_named and colors.to_hex(mixed[1]) != colors.to_hex("red") != colors.to_hex(mixed[2])

    plt = _pyplot()
    tower = load_tower(REPO / "examples/tower5.json")  # red, green, blue, yellow, purple
    fig, (side, top) = plt.subplots(1, 2)
    draw_tower(side, top, tower)
    faces = [colors.to_hex(p.get_facecolor(), keep_alpha=False) for p in side.patches]
    assert faces == [colors.to_hex(b.name) for b in tower.blocks]
    assert side.get_legend() is None  # the colours say it
    x_lo, x_hi = side.get_xlim()
    assert (x_hi - x_lo) >= 0.5 * side.get_ylim()[1]  # a tall tower's side view is not a sliver
    assert len(side.get_xticks()) <= 6
    plt.close(fig)

    fig, (side, top) = plt.subplots(1, 2)
    draw_tower(side, top, load_tower(REPO / "examples/mixed.json"))  # base, side, slab, top: not colours
    assert [t.get_text() for t in side.get_legend().get_texts()] == ["top", "slab", "side", "base"]
    plt.close(fig)

    answer = {"chosen": {"x": 0.0, "y": 0.0, "z": 0.275, "yaw": 0.0, "orientation": [0, 0, 0, 1],
                         "p_stable": 1.0, "ci": [1.0, 1.0]},
              "block": {"name": "next", "size": [0.05] * 3, "mass": 0.1}, "threshold": 0.9, "cleared": [0],
              "strategy": "centroid", "rollouts": 1, "adaptive": True,
              "grid": {"n": 1, "support_index": 4, "candidates": [{"x": 0.0, "y": 0.0, "p": 1.0, "yaw_rel": 0.0,
                                                                    "cleared": True}],
                       "frame": {"x": 0.0, "y": 0.0, "yaw": 0.0, "half_extents": [0.025, 0.025]}}}
    path = placement_picture(tower, answer, tmp_path / "p.png")
    assert path.stat().st_size > 10_000


def test_the_answer_is_printed_before_its_picture_is_drawn(capsys):
    seen = []

    def draw() -> Path:
        seen.append(capsys.readouterr().out)
        return Path("x.png")

    _emit({"p_stable": 1.0}, False, "THE ANSWER", draw)
    assert seen == ["THE ANSWER\n"] and capsys.readouterr().out == "  picture: x.png\n"
    probe = subprocess.run([sys.executable, "-c", "import sys, stackcause.cli, stackcause.pictures; "
                            "print('matplotlib' in sys.modules)"], capture_output=True, text=True, check=True)
    assert probe.stdout.strip() == "False"  # imported only when a picture is drawn


# -- examples, version, evaluate's output ---------------------------------------------------------------------


def test_examples_ship_as_package_data_and_can_be_listed_and_copied(tmp_path):
    assert "tower5.json" in examples.names() and examples.path("tower5") == examples.folder() / "tower5.json"
    with pytest.raises(InvalidInput, match="no example named 'nope'"):
        examples.path("nope")
    listing = stackcause("examples")
    assert listing.returncode == 0 and "tower5.json" in listing.stdout and "episode_toy.json" in listing.stdout
    copied = stackcause("examples", "--copy", str(tmp_path / "ex"))
    assert copied.returncode == 0 and sorted(p.name for p in (tmp_path / "ex").glob("*.json")) == examples.names()
    assert_clean_error(stackcause("examples", "--copy", str(tmp_path / "ex")), "pass --force to overwrite")
    assert stackcause("examples", "--copy", str(tmp_path / "ex"), "--force").returncode == 0
    version = stackcause("--version")
    assert version.returncode == 0 and version.stdout.strip() == "stackcause 0.1.0"


def test_evaluate_writes_under_out_unless_told_otherwise():
    args = build_parser().parse_args(["evaluate", "--report"])
    assert args.report == Path("out/evaluation")
    assert build_parser().parse_args(["evaluate"]).report is None
    assert build_parser().parse_args(["evaluate", "--report", "elsewhere"]).report == Path("elsewhere")
    readme = (REPO / "README.md").read_text()
    assert "--report docs/report" not in readme.split("## Evaluation")[1].split("```")[1]


def test_the_work_estimate_prices_what_is_left_at_the_measured_rates():
    clock = WorkEstimate()
    clock.add("predictions", 20)
    clock.add("episodes", 10)
    assert clock.remaining_s() is None and clock.summary() == "20 predictions, 10 episodes"
    clock.start("predictions", 0.0)
    clock.advance("predictions", 10, 5.0)  # 0.5 s each
    assert clock.remaining_s() == pytest.approx(10 * 0.5 + 10 * 0.5)  # episodes priced at the only known rate
    clock.advance("predictions", 10, 10.0)
    clock.advance("episodes", 1, 14.0)  # 4 s each
    assert clock.remaining_s() == pytest.approx(9 * 4.0)
    assert format_duration(36) == "36 s" and format_duration(600) == "10 min" and format_duration(7200) == "2.0 h"


# -- a plain install, from a robot's folder --------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.farm
def test_a_plain_wheel_install_works_from_a_folder_with_its_own_plugins_and_workers(tmp_path):
    """Build the wheel, install it (not editable) into a fresh venv, run from a folder that shadows the names.

    The new venv gets the engines and libraries of this one by a path entry (no second download), while
    ``stackcause`` itself comes only from the wheel: this venv's editable finder is not on that path."""
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(dist), str(REPO)],
                   check=True, capture_output=True, timeout=300)
    [wheel] = dist.glob("stackcause-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False)
    python = env_dir / "bin" / "python"
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", site, str(wheel)],
                   check=True, capture_output=True, timeout=300)
    ours = subprocess.run([sys.executable, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    (Path(site) / "zz-libraries.pth").write_text(ours + "\n")  # a plain path entry: its .pth files do not run
    robot = tmp_path / "robot"
    for name in ("plugins", "workers", "coordinator", "examples"):
        (robot / name).mkdir(parents=True)
        (robot / name / "__init__.py").write_text(f"raise ImportError('the robot repository\\'s own {name}')\n")
    run = lambda *args: subprocess.run([str(python), *args], cwd=robot, capture_output=True, text=True,  # noqa: E731
                                       timeout=180, env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    where = run("-c", "import stackcause, stackcause.examples as e; from stackcause.backends import default_registry; "
                      "print(stackcause.__file__); print(e.folder()); print(default_registry().names())")
    assert where.returncode == 0, where.stderr
    assert where.stdout.splitlines() == [f"{site}/stackcause/__init__.py", f"{site}/stackcause/examples",
                                         "['mujoco', 'pybullet']"]
    predict = run("-m", "stackcause.cli", "predict", f"{site}/stackcause/examples/tower5.json", "--workers", "1",
                  "--sensor-sigma", "0.003", "--samples", "50", "--json")
    assert predict.returncode == 0, predict.stderr
    answer = json.loads(predict.stdout)
    assert answer["p_stable"] == 1.0 and answer["samples"] == 50
    copied = run("-m", "stackcause.cli", "examples", "--copy", "mine")
    assert copied.returncode == 0 and (robot / "mine" / "offset_top.json").is_file()
