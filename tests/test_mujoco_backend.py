"""MuJoCo backend: registration, options, determinism and tower physics.

Physics expectations come from the static centre-of-mass rule for a single
column: for every interface, the centre of mass of the blocks above must lie
inside the overlap of the two touching faces.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pluggy
import pytest

pytest.importorskip("mujoco")

import stackcause.plugins.mujoco_backend as mujoco_plugin  # noqa: E402
from stackcause import hookspecs  # noqa: E402
from stackcause.backends import BackendRegistry, make_registry  # noqa: E402
from stackcause.errors import InvalidInput, SimulationFailed  # noqa: E402
from stackcause.physics import BlockBody, RolloutOutcomes, Scene, SimSettings  # noqa: E402

from .scenes import MIXED, column, com_margin_m, cube_scene, mixed_scene, noisy_poses, staircase, tilted_column  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FIELDS = ("fell", "block_fell", "max_displacement_m", "max_tilt_deg", "sim_time_s", "final_poses")


# --------------------------------------------------------------------------- helpers


def rows(out: RolloutOutcomes, index: np.ndarray) -> RolloutOutcomes:
    return RolloutOutcomes(**{f: None if getattr(out, f) is None else getattr(out, f)[index] for f in FIELDS})


def assert_identical(a: RolloutOutcomes, b: RolloutOutcomes) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), name


@pytest.fixture(scope="module")
def backend():
    with mujoco_plugin.create() as b:
        yield b


# --------------------------------------------------------------------------- plugin and registry


def test_default_registry_finds_mujoco():
    from stackcause import backends

    try:
        registry = backends.default_registry()
    except ModuleNotFoundError as exc:  # another built-in plugin not written yet
        if exc.name and exc.name.startswith("stackcause.plugins.") and exc.name != "stackcause.plugins.mujoco_backend":
            pytest.skip(f"built-in plugin {exc.name} is missing, so the default registry cannot load")
        raise
    assert "mujoco" in registry.names()
    backend_type = registry.get("mujoco")
    assert backend_type.available()
    assert backend_type.engine_modules == ("mujoco",)
    assert "pip install" in backend_type.install_hint
    assert "timestep_s" in backend_type.options


def only_mujoco_registry() -> BackendRegistry:
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    pm.register(mujoco_plugin, name="mujoco")
    return make_registry(pm)


def test_registry_creates_a_working_backend_with_options():
    with only_mujoco_registry().create("mujoco", timestep_s=0.005, solref=[0.01, 1.0], threads=2) as backend:
        assert backend.name == "mujoco"
        info = backend.describe()
        assert info["timestep_s"] == 0.005 and info["solref"] == [0.01, 1.0] and info["threads"] == 2
        out = backend.simulate(cube_scene(2), column(cube_scene(2))[None], SimSettings())
        assert not out.fell[0]


def test_plugin_module_does_not_import_mujoco():
    code = "import sys, stackcause.plugins.mujoco_backend; print('mujoco' in sys.modules)"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_describe_reports_engine_version_and_solver_settings(backend):
    import mujoco

    info = backend.describe()
    assert info["name"] == "mujoco" and info["engine_version"] == mujoco.__version__
    assert info["solver"] == "newton" and info["cone"] == "pyramidal" and info["condim"] == 3
    for key in ("timestep_s", "solref", "solimp", "contact_margin_m", "iterations", "driver", "threads"):
        assert key in info


# --------------------------------------------------------------------------- options and input validation


@pytest.mark.parametrize(
    "options, option",
    [
        ({"timestep": 0.002}, "timestep"),
        ({"timestep_s": 0.0}, "timestep_s"),
        ({"timestep_s": 0.05}, "timestep_s"),
        ({"timestep_s": "fast"}, "timestep_s"),
        ({"timestep_s": float("nan")}, "timestep_s"),
        ({"solref": [0.02]}, "solref"),
        ({"solref": "0.02 1"}, "solref"),
        ({"solref": [0.02, -1.0]}, "solref"),
        ({"solref": [0.005, 1.0]}, "solref"),  # below 2 * the default 10 ms step
        ({"solimp": [0.9, 0.95]}, "solimp"),
        ({"solimp": [0.99, 1.0, 0.001]}, "solimp"),
        ({"solimp": [0.999, 0.99, 0.001]}, "solimp"),
        ({"threads": -1}, "threads"),
        ({"threads": 1.5}, "threads"),
        ({"threads": True}, "threads"),
        ({"iterations": 0}, "iterations"),
        ({"driver": "gpu"}, "driver"),
        ({"contact_margin_m": 0.01}, "contact_margin_m"),
        ({"contact_margin_m": 1e-5, "contact_preload_m": 2e-5}, "contact_preload_m"),
        ({"table_friction": -0.1}, "table_friction"),
    ],
)
def test_invalid_options_name_the_option(options, option):
    with pytest.raises(InvalidInput) as info:
        mujoco_plugin.create(**options)
    assert isinstance(info.value, ValueError)
    assert info.value.field == f"backend.options.{option}"
    assert option in str(info.value)


def test_valid_options_are_used():
    with mujoco_plugin.create(timestep_s=0.004, solref=(0.008, 1.0), solimp=(0.99, 0.999, 0.001), iterations=50) as b:
        info = b.describe()
        model = b.model(cube_scene(2))
    assert info["timestep_s"] == 0.004 and info["iterations"] == 50
    assert model.opt.timestep == 0.004 and model.opt.iterations == 50
    assert np.allclose(model.geom_solref[1], [0.008, 1.0])
    assert np.allclose(model.geom_solimp[1, :3], [0.99, 0.999, 0.001])
    assert model.opt.cone == 0 and model.opt.solver == 2  # pyramidal, Newton


@pytest.mark.parametrize("shape", [(2, 3, 7), (2, 2, 6), (4, 7)])
def test_poses_of_the_wrong_shape_are_rejected(backend, shape):
    with pytest.raises(InvalidInput) as info:
        backend.simulate(cube_scene(2), np.zeros(shape), SimSettings())
    assert info.value.field == "poses"


def test_non_finite_poses_and_zero_quaternions_are_rejected(backend):
    poses = column(cube_scene(2))[None].copy()
    poses[0, 1, 0] = np.nan
    with pytest.raises(InvalidInput):
        backend.simulate(cube_scene(2), poses, SimSettings())
    poses = column(cube_scene(2))[None].copy()
    poses[0, 1, 3:7] = 0.0
    with pytest.raises(InvalidInput):
        backend.simulate(cube_scene(2), poses, SimSettings())


def test_closed_backend_refuses_to_simulate():
    backend = mujoco_plugin.create()
    backend.close()
    with pytest.raises(SimulationFailed):
        backend.simulate(cube_scene(2), column(cube_scene(2))[None], SimSettings())


@pytest.mark.parametrize("driver", ["batch", "loop"])
def test_a_diverging_rollout_raises_simulation_failed_naming_it(driver, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warning to MUJOCO_LOG.TXT in the working directory
    scene = cube_scene(2)
    poses = np.repeat(column(scene)[None], 3, axis=0)
    poses[2, 1, 0] = 1e11  # beyond MuJoCo's sane range: mj_step flags and resets it
    with mujoco_plugin.create(driver=driver) as b, pytest.raises(SimulationFailed) as info:
        b.simulate(scene, poses, SimSettings())
    assert info.value.details["rollout"] == 2


def test_empty_batch_gives_empty_outcomes(backend):
    out = backend.simulate(cube_scene(3), np.zeros((0, 3, 7)), SimSettings(record_final_poses=True))
    assert len(out) == 0 and out.block_fell.shape == (0, 3) and out.final_poses.shape == (0, 3, 7)


# --------------------------------------------------------------------------- determinism


@pytest.fixture(scope="module")
def mixed_batch():
    scene = cube_scene(5)
    poses = noisy_poses(scene, 12, sd_m=0.012, seed=3)  # a mix of standing and falling towers
    return scene, poses, SimSettings(record_final_poses=True)


def test_outcomes_do_not_depend_on_batch_split_or_order(backend, mixed_batch):
    scene, poses, settings = mixed_batch
    whole = backend.simulate(scene, poses, settings)
    assert 0 < whole.fell.sum() < 12, "the sample should mix outcomes"
    with mujoco_plugin.create() as other:
        other.simulate(cube_scene(3), noisy_poses(cube_scene(3), 2, 0.02, seed=9), settings)  # unrelated history
        parts = RolloutOutcomes.concatenate(
            [other.simulate(scene, poses[:5], settings), other.simulate(scene, poses[5:], settings)]
        )
        reverse = other.simulate(scene, poses[::-1], settings)
    assert_identical(whole, parts)
    assert_identical(whole, rows(reverse, np.arange(11, -1, -1)))


def test_batch_driver_is_bit_identical_to_a_plain_mj_step_loop(backend, mixed_batch):
    scene, poses, settings = mixed_batch
    with mujoco_plugin.create(driver="loop") as loop, mujoco_plugin.create(threads=2, max_batch=5) as threaded:
        reference = loop.simulate(scene, poses, settings)
        assert_identical(backend.simulate(scene, poses, settings), reference)
        assert_identical(threaded.simulate(scene, poses, settings), reference)


def test_outcomes_are_identical_in_a_fresh_process(backend, mixed_batch, tmp_path):
    scene, poses, settings = mixed_batch
    np.save(tmp_path / "poses.npy", poses[:4])
    here = backend.simulate(scene, poses[:4], settings)
    code = (
        "import sys, numpy as np\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "from stackcause.plugins.mujoco_engine import MujocoBackend\n"
        "from stackcause.physics import BlockBody, Scene, SimSettings\n"
        "scene = Scene(tuple(BlockBody(f'cube{i}', (0.05, 0.05, 0.05), 0.1, 0.5) for i in range(5)))\n"
        "out = MujocoBackend().simulate(scene, np.load(sys.argv[2]), SimSettings(record_final_poses=True))\n"
        "np.save(sys.argv[3], np.concatenate([out.final_poses.ravel(), out.max_displacement_m, out.sim_time_s]))\n"
    )
    result = tmp_path / "there.npy"
    subprocess.run([sys.executable, "-c", code, str(REPO), str(tmp_path / "poses.npy"), str(result)], check=True)
    expected = np.concatenate([here.final_poses.ravel(), here.max_displacement_m, here.sim_time_s])
    assert np.array_equal(np.load(result), expected)


def test_bare_loop_agrees_with_the_plugin(backend, mixed_batch):
    from bench.bare_mujoco import bare_rollouts

    scene, poses, settings = mixed_batch
    assert np.array_equal(bare_rollouts(scene, poses, settings), backend.simulate(scene, poses, settings).fell)


# --------------------------------------------------------------------------- physics


def test_aligned_ten_cube_column_stands_still(backend):
    scene = cube_scene(10)
    out = backend.simulate(scene, column(scene)[None], SimSettings())
    assert not out.fell[0] and not out.block_fell[0].any()
    assert out.max_displacement_m[0] < 1e-4 and out.max_tilt_deg[0] < 0.01
    assert out.sim_time_s[0] == pytest.approx(SimSettings().settle_time_s)


def test_a_block_lying_on_its_side_rests_without_moving(backend):
    """Contact offsets follow each block's up axis, whichever face it lies on."""
    scene = Scene((BlockBody("base", (0.05, 0.05, 0.05), 0.1, 0.5), BlockBody("bar", (0.08, 0.04, 0.02), 0.05, 0.5)))
    flat = column(scene)
    side = flat.copy()
    side[1, 2] = 0.05 + 0.02  # lying on its 0.08 x 0.02 face: local y points up
    side[1, 3:7] = [np.sin(np.pi / 4), 0.0, 0.0, np.cos(np.pi / 4)]
    both = backend.simulate(scene, np.stack([flat, side]), SimSettings())
    assert not both.fell.any()
    assert both.max_displacement_m.max() < 1e-4
    alone = backend.simulate(scene, side[None], SimSettings())
    assert alone.max_displacement_m[0] == both.max_displacement_m[1]


MIXED_TOWERS = [
    ("wide-on-narrow", ["narrow", "wide"], [(1.0, 0.0)]),
    ("slabs", ["slab", "slab", "slab", "slab"], [(1.0, 0.2), (0.8, 0.3), (1.0, 0.1)]),
    ("mixed-5", ["cube", "narrow", "wide", "slab", "narrow"], [(1.0, 0.0), (0.5, 0.5), (1.0, -0.2), (0.7, 0.1)]),
    (
        "mixed-8",
        ["wide", "slab", "narrow", "cube", "wide", "slab", "narrow", "wide"],
        [(0.3, 1.0), (0.2, 0.9), (0.4, 1.0), (0.0, 1.0), (0.3, 0.6), (-0.2, 0.8), (0.5, 0.5)],
    ),
    ("cubes-10", ["cube"] * 10, [(1.0, 0.3), (-0.5, 0.2), (1.0, 0.0), (0.2, -0.6), (0.9, 0.1)] + [(0.3, 0.3)] * 4),
]


@pytest.mark.parametrize("name, kinds, steps", MIXED_TOWERS, ids=[t[0] for t in MIXED_TOWERS])
@pytest.mark.parametrize("stable", [True, False], ids=["stable", "unstable"])
def test_mixed_towers_follow_the_centre_of_mass_rule(backend, name, kinds, steps, stable):
    """A margin of 6% of the narrowest width either side of the tipping limit is called right."""
    scene = mixed_scene(kinds, density=800.0)
    narrowest = min(min(MIXED[k][:2]) for k in kinds)
    target = (0.06 if stable else -0.06) * narrowest
    xy = staircase(scene, np.array(steps, dtype=float), target)
    assert com_margin_m(scene, xy) == pytest.approx(target, abs=1e-6)
    out = backend.simulate(scene, column(scene, xy)[None], SimSettings())
    assert bool(out.fell[0]) is (not stable)


def test_a_near_limit_staircase_tilted_by_thousandths_of_a_degree_still_stands(backend):
    scene = cube_scene(6)
    xy = staircase(scene, np.array([(0.7, 0.7)] * 5), 0.005)  # 5 mm inside the static limit
    assert not backend.simulate(scene, column(scene, xy)[None], SimSettings()).fell[0]
    assert not backend.simulate(scene, tilted_column(scene, xy, 0.003)[None], SimSettings()).fell[0]


def test_snapping_makes_near_contacts_exact_and_leaves_real_gaps_alone():
    from stackcause.plugins.mujoco_engine import snap_to_contact

    scene = cube_scene(3)
    poses = column(scene)[None].copy()
    poses[0, 1, 2] += 2e-5  # 20 um up: rounding, set down
    poses[0, 2, 2] += 2e-5 + 3e-3  # 3 mm above its support: a real drop, left alone
    half = np.radians(0.02) / 2
    poses[0, 0, 3:7] = [np.sin(half), 0.0, 0.0, np.cos(half)]
    snapped = snap_to_contact(scene, poses, 0.05, 5e-5)
    np.testing.assert_allclose(snapped[0, :2, 2], [0.025, 0.075], atol=1e-12)
    assert snapped[0, 2, 2] == pytest.approx(poses[0, 2, 2])
    np.testing.assert_allclose(snapped[0, 0, 3:7], [0, 0, 0, 1], atol=1e-12)
    assert np.array_equal(snap_to_contact(scene, poses, 0.0, 0.0), poses)
