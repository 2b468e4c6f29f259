"""PyBullet backend: registration, options, determinism and tower physics.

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

pytest.importorskip("pybullet")

import stackcause.plugins.pybullet_backend as pybullet_plugin  # noqa: E402
from stackcause import hookspecs  # noqa: E402
from stackcause.backends import BackendRegistry, make_registry  # noqa: E402
from stackcause.errors import InvalidInput, SimulationFailed  # noqa: E402
from stackcause.physics import RolloutOutcomes, SimSettings  # noqa: E402

from .scenes import MIXED, column, com_margin_m, cube_scene, mixed_scene, noisy_poses, staircase, tilted_column  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def backend():
    from stackcause.plugins.pybullet_engine import PybulletBackend

    with PybulletBackend() as b:
        yield b


def assert_identical(a: RolloutOutcomes, b: RolloutOutcomes) -> None:
    for name in ("fell", "block_fell", "max_displacement_m", "max_tilt_deg", "sim_time_s", "final_poses"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), name


# --------------------------------------------------------------------------- plugin and registry


def test_default_registry_finds_pybullet():
    from stackcause import backends

    try:
        registry = backends.default_registry()
    except ModuleNotFoundError as exc:  # another built-in plugin not written yet
        if exc.name and exc.name.startswith("stackcause.plugins.") and exc.name != "stackcause.plugins.pybullet_backend":
            pytest.skip(f"built-in plugin {exc.name} is missing, so the default registry cannot load")
        raise
    assert "pybullet" in registry.names()
    backend_type = registry.get("pybullet")
    assert backend_type.available()
    assert backend_type.engine_modules == ("pybullet",)
    assert "pip install" in backend_type.install_hint


def only_pybullet_registry() -> BackendRegistry:
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    pm.register(pybullet_plugin, name="pybullet")
    return make_registry(pm)


def test_registry_creates_a_working_backend():
    backend = only_pybullet_registry().create("pybullet", solver_iterations=60)
    try:
        assert backend.name == "pybullet"
        assert backend.describe()["solver_iterations"] == 60
    finally:
        backend.close()


def test_plugin_module_does_not_import_pybullet():
    code = "import sys, stackcause.plugins.pybullet_backend; print('pybullet' in sys.modules)"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_describe_reports_engine_version_and_settings(backend):
    info = backend.describe()
    assert info["name"] == "pybullet"
    assert info["engine_version"].startswith("3.")
    for key in ("timestep_s", "solver_iterations", "contact_erp"):
        assert key in info


# --------------------------------------------------------------------------- options and input validation


@pytest.mark.parametrize(
    "options, option",
    [
        ({"timestep": 0.002}, "timestep"),
        ({"timestep_s": 0.0}, "timestep_s"),
        ({"timestep_s": "fast"}, "timestep_s"),
        ({"timestep_s": float("nan")}, "timestep_s"),
        ({"solver_iterations": 0}, "solver_iterations"),
        ({"solver_iterations": 10.5}, "solver_iterations"),
        ({"solver_iterations": True}, "solver_iterations"),
        ({"contact_erp": 2.0}, "contact_erp"),
    ],
)
def test_invalid_options_name_the_option(options, option):
    with pytest.raises(InvalidInput) as info:
        pybullet_plugin.create(**options)
    assert option in str(info.value)
    assert info.value.field == f"backend.options.{option}"


def test_valid_options_are_used():
    from stackcause.plugins.pybullet_engine import PybulletBackend

    with PybulletBackend(timestep_s=0.0025, solver_iterations=80) as b:
        info = b.describe()
    assert info["timestep_s"] == 0.0025 and info["solver_iterations"] == 80


@pytest.mark.parametrize("shape", [(2, 3, 7), (2, 2, 6), (4, 7)])
def test_poses_of_the_wrong_shape_are_rejected(backend, shape):
    with pytest.raises(InvalidInput) as info:
        backend.simulate(cube_scene(2), np.zeros(shape), SimSettings())
    assert info.value.field == "poses"


def test_non_finite_poses_are_rejected(backend):
    poses = column(cube_scene(2))[None].copy()
    poses[0, 1, 0] = np.nan
    with pytest.raises(InvalidInput):
        backend.simulate(cube_scene(2), poses, SimSettings())


def test_closed_backend_refuses_to_simulate():
    backend = pybullet_plugin.create()
    backend.close()
    with pytest.raises(SimulationFailed):
        backend.simulate(cube_scene(2), column(cube_scene(2))[None], SimSettings())


def test_empty_batch_gives_empty_outcomes(backend):
    out = backend.simulate(cube_scene(3), np.zeros((0, 3, 7)), SimSettings(record_final_poses=True))
    assert len(out) == 0 and out.block_fell.shape == (0, 3) and out.final_poses.shape == (0, 3, 7)


# --------------------------------------------------------------------------- determinism


def test_outcomes_do_not_depend_on_batch_split_order_or_history(backend):
    from stackcause.plugins.pybullet_engine import PybulletBackend

    scene = cube_scene(5)
    poses = noisy_poses(scene, 8, sd_m=0.012, seed=3)  # a mix of standing and falling towers
    settings = SimSettings(record_final_poses=True)
    whole = backend.simulate(scene, poses, settings)
    assert whole.fell.any() and not whole.fell.all(), "the sample should mix outcomes"

    with PybulletBackend() as other:
        other.simulate(cube_scene(3), noisy_poses(cube_scene(3), 2, 0.02, seed=9), settings)  # unrelated history
        parts = RolloutOutcomes.concatenate(
            [other.simulate(scene, poses[:3], settings), other.simulate(scene, poses[3:], settings)]
        )
        reverse = other.simulate(scene, poses[::-1], settings)
    assert_identical(whole, parts)
    flipped = RolloutOutcomes(
        fell=reverse.fell[::-1],
        block_fell=reverse.block_fell[::-1],
        max_displacement_m=reverse.max_displacement_m[::-1],
        max_tilt_deg=reverse.max_tilt_deg[::-1],
        sim_time_s=reverse.sim_time_s[::-1],
        final_poses=reverse.final_poses[::-1],
    )
    assert_identical(whole, flipped)


def test_outcomes_are_identical_in_a_fresh_process(backend, tmp_path):
    scene = cube_scene(4)
    poses = noisy_poses(scene, 3, sd_m=0.012, seed=5)
    np.save(tmp_path / "poses.npy", poses)
    here = backend.simulate(scene, poses, SimSettings(record_final_poses=True))
    code = (
        "import sys, numpy as np\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "from stackcause.plugins.pybullet_engine import PybulletBackend\n"
        "from stackcause.physics import BlockBody, Scene, SimSettings\n"
        "scene = Scene(tuple(BlockBody(f'cube{i}', (0.05, 0.05, 0.05), 0.1, 0.5) for i in range(4)))\n"
        "out = PybulletBackend().simulate(scene, np.load(sys.argv[2]), SimSettings(record_final_poses=True))\n"
        "np.save(sys.argv[3], np.concatenate([out.final_poses.ravel(), out.max_displacement_m, out.sim_time_s]))\n"
    )
    result = tmp_path / "there.npy"
    subprocess.run([sys.executable, "-c", code, str(REPO), str(tmp_path / "poses.npy"), str(result)], check=True)
    expected = np.concatenate([here.final_poses.ravel(), here.max_displacement_m, here.sim_time_s])
    assert np.array_equal(np.load(result), expected)


# --------------------------------------------------------------------------- physics


def test_aligned_ten_cube_column_stands(backend):
    scene = cube_scene(10)
    out = backend.simulate(scene, column(scene)[None], SimSettings())
    assert not out.fell[0]
    assert not out.block_fell[0].any()
    assert out.max_displacement_m[0] < 0.003
    assert SimSettings().settle_time_s <= out.sim_time_s[0] < SimSettings().horizon_s


MIXED_TOWERS = [
    ("wide-on-narrow", ["narrow", "wide"], [(1.0, 0.0)]),
    ("slabs", ["slab", "slab", "slab", "slab"], [(1.0, 0.2), (0.8, 0.3), (1.0, 0.1)]),
    ("mixed-5", ["cube", "narrow", "wide", "slab", "narrow"], [(1.0, 0.0), (0.5, 0.5), (1.0, -0.2), (0.7, 0.1)]),
    (
        "mixed-6",
        ["wide", "slab", "narrow", "cube", "wide", "slab"],
        [(0.3, 1.0), (0.2, 0.9), (0.4, 1.0), (0.0, 1.0), (0.3, 0.6)],
    ),
]


@pytest.mark.parametrize("name, kinds, steps", MIXED_TOWERS, ids=[t[0] for t in MIXED_TOWERS])
@pytest.mark.parametrize("stable", [True, False], ids=["stable", "unstable"])
def test_mixed_towers_follow_the_centre_of_mass_rule(backend, name, kinds, steps, stable):
    """A 10%-of-width margin either side of the tipping limit is called right."""
    scene = mixed_scene(kinds, density=600.0)
    narrowest = min(min(MIXED[k][:2]) for k in kinds)
    target = (0.1 if stable else -0.1) * narrowest
    xy = staircase(scene, np.array(steps, dtype=float), target)
    assert com_margin_m(scene, xy) == pytest.approx(target, abs=1e-6)
    out = backend.simulate(scene, column(scene, xy)[None], SimSettings())
    assert bool(out.fell[0]) is (not stable)


def test_a_near_limit_staircase_tilted_by_thousandths_of_a_degree_still_stands(backend):
    scene = cube_scene(6)
    xy = staircase(scene, np.array([(0.7, 0.7)] * 5), 0.005)  # 5 mm inside the static limit
    assert not backend.simulate(scene, column(scene, xy)[None], SimSettings()).fell[0]
    assert not backend.simulate(scene, tilted_column(scene, xy, 0.003)[None], SimSettings()).fell[0]
