"""Observation conditioning: towers as perception reports them become towers that can exist."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stackcause import geometry
from stackcause.conditioning import Tolerances, condition_observation, lay_flat
from stackcause.errors import InvalidInput, InvalidTower
from stackcause.noise import SensorNoise, sample_true_states
from stackcause.tower import load_tower, parse_tower

CUBE = 0.05


def block(name: str, x: float = 0.0, z: float = 0.025, size=(CUBE, CUBE, CUBE), y: float = 0.0, q=(0, 0, 0, 1)):
    return {"name": name, "size": list(size), "mass": 0.1, "position": [x, y, z], "orientation": list(q)}


def tilt_quat(deg: float, axis=(1.0, 0.0, 0.0), yaw_deg: float = 0.0) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    half = math.radians(deg) / 2
    tilt = np.r_[axis * math.sin(half), math.cos(half)]
    return geometry.quat_multiply(tilt, geometry.yaw_quat(math.radians(yaw_deg)))


def raw(blocks: list[dict]) -> "parse_tower":
    return parse_tower({"blocks": blocks}, check_physics=False)


@pytest.mark.parametrize("deg", [0.001, 0.01, 0.1, 0.5, 1.0, 2.0, 4.9])
def test_tilted_blocks_are_laid_flat_on_their_face_with_their_yaw_kept(deg):
    q = tilt_quat(deg, axis=(0.3, 1.0, 0.0), yaw_deg=17.0)
    flat, angle = lay_flat(q)
    assert math.degrees(float(angle)) == pytest.approx(deg, rel=1e-6)
    assert float(geometry.tilt_from_vertical_rad(flat)) < 1e-9
    yaw = math.degrees(2 * math.atan2(flat[2], flat[3]))
    assert yaw == pytest.approx(17.0, abs=deg * 0.01 + 1e-6)  # a tilt about a horizontal axis hardly turns the heading


def test_a_block_on_its_side_stays_on_its_side():
    s = math.sin(math.pi / 4)
    side = geometry.quat_multiply(tilt_quat(1.5, axis=(0, 1, 0)), np.array([s, 0, 0, s]))
    t = condition_observation(raw([block("bar", size=(0.1, 0.02, 0.05), z=0.01, q=side)])).tower
    assert t.top_z() == pytest.approx(0.02)  # lies on its 0.10 x 0.05 face: 2 cm tall
    np.testing.assert_allclose(np.abs(geometry.quat_to_matrix(t.poses[0, 3:7])[2]), [0, 1, 0], atol=1e-9)


def test_the_five_block_tower_tilted_one_degree_is_laid_flat_and_reported(examples_dir):
    data = json.loads((examples_dir / "tower5.json").read_text())
    rng = np.random.default_rng(3)
    for b in data["blocks"]:
        b["orientation"] = list(tilt_quat(1.0, axis=rng.normal(size=3) * [1, 1, 0] + [0, 0, 1e-9]))
    conditioned = condition_observation(parse_tower(data, check_physics=False))
    assert [c.block for c in conditioned.corrections] == [b["name"] for b in data["blocks"]]
    assert all(c.tilt_deg == pytest.approx(1.0, abs=1e-6) for c in conditioned.corrections)
    np.testing.assert_allclose(conditioned.tower.poses[:, 2], load_tower(examples_dir / "tower5.json").poses[:, 2], atol=1e-12)
    assert "laid flat (1.00 deg)" in conditioned.corrections[0].text()


def test_perception_noise_of_2_mm_on_every_coordinate_is_accepted_and_reported(examples_dir):
    data = json.loads((examples_dir / "tower5.json").read_text())
    clean = load_tower(examples_dir / "tower5.json")
    for seed in range(20):
        rng = np.random.default_rng(seed)
        noisy = json.loads(json.dumps(data))
        for b in noisy["blocks"]:
            b["position"] = [v + rng.normal(0, 0.002) for v in b["position"]]
        conditioned = condition_observation(parse_tower(noisy, check_physics=False))
        t = conditioned.tower
        np.testing.assert_allclose(t.poses[:, 2], clean.poses[:, 2], atol=1e-12)  # every block exactly seated
        np.testing.assert_allclose(t.poses[:, :2], [b["position"][:2] for b in noisy["blocks"]])  # x, y kept
        summary = conditioned.summary()
        assert summary["max_seat_mm"] > 0 and len(summary["blocks"]) == 5


def test_beyond_the_tolerance_the_error_names_the_block_the_amount_and_the_limit():
    with pytest.raises(InvalidTower) as info:
        condition_observation(raw([block("a"), block("b", z=0.087)]))
    assert info.value.field == "tower.blocks[1].position"
    assert "'b' floats 12.0 mm above 'a'" in info.value.message
    assert info.value.details["limit"] == pytest.approx(0.010) and info.value.details["block"] == "b"
    with pytest.raises(InvalidTower, match="tilted 7.00 degrees") as info:
        condition_observation(raw([block("a", q=tilt_quat(7.0))]))
    assert info.value.details["limit"] == 5.0
    # both tolerances are the caller's to set
    condition_observation(raw([block("a"), block("b", z=0.087)]), Tolerances(position_m=0.015))
    condition_observation(raw([block("a", q=tilt_quat(7.0))]), Tolerances(tilt_deg=8.0))


def test_strict_mode_refuses_what_it_would_otherwise_correct():
    tower = raw([block("a"), block("b", z=0.0755)])
    condition_observation(tower)
    with pytest.raises(InvalidTower, match="strict: nothing is corrected"):
        condition_observation(tower, Tolerances(strict=True))
    with pytest.raises(InvalidTower, match="strict"):
        condition_observation(raw([block("a", q=tilt_quat(0.01))]), Tolerances(strict=True))
    exact = raw([block("a"), block("b", z=0.075)])
    assert not condition_observation(exact, Tolerances(strict=True)).changed


def test_side_by_side_blocks_that_seem_to_overlap_are_pushed_apart_not_stacked():
    # two pillars seen 1 mm into each other, a bridge on top seen 0.5 mm into them
    t = raw([block("l", x=-0.024), block("r", x=0.025, z=0.026),
             block("bridge", size=(0.12, 0.05, 0.02), z=0.0595)])
    conditioned = condition_observation(t)
    poses = conditioned.tower.poses
    assert poses[0, 2] == poses[1, 2] == pytest.approx(0.025)  # both pillars on the table
    assert poses[1, 0] - poses[0, 0] == pytest.approx(CUBE)  # now exactly touching
    assert poses[2, 2] == pytest.approx(0.06)
    by_name = {c.block: c for c in conditioned.corrections}
    assert by_name["r"].push_m == pytest.approx(0.001) and by_name["r"].push_from == "l"
    assert by_name["bridge"].rests_on == ("l", "r")


def test_blocks_listed_out_of_order_are_named():
    with pytest.raises(InvalidTower, match="listed after it"):
        condition_observation(raw([block("top", z=0.075), block("bottom")]))


def test_sampled_true_states_keep_side_by_side_blocks_beside_each_other():
    t = condition_observation(raw([block("l", x=-0.025), block("r", x=0.025),
                                   block("bridge", size=(0.12, 0.05, 0.02), z=0.06)])).tower
    states = sample_true_states(t.poses, t.sizes, SensorNoise.isotropic(0.004), 0, np.arange(400))
    assert np.all(states[:, :2, 2] == pytest.approx(0.025))  # no pillar ever lifted onto the other
    gap = states[:, 1, 0] - states[:, 0, 0]
    assert np.all(gap >= CUBE - 1e-9) and np.mean(np.isclose(gap, CUBE)) > 0.2  # touching where drawn into each other
    assert np.all(states[:, 2, 2] == pytest.approx(0.06))


def test_a_column_samples_exactly_as_before():
    t = condition_observation(raw([block("a"), block("b", z=0.075), block("c", z=0.125)])).tower
    states = sample_true_states(t.poses, t.sizes, SensorNoise.isotropic(0.003, 0.05), 5, np.arange(50))
    np.testing.assert_array_equal(states, geometry.settle_heights(t.sizes, states))


def test_tolerances_from_requests_are_checked():
    assert Tolerances.from_dict({"tilt_deg": 3, "strict": True}) == Tolerances(tilt_deg=3.0, strict=True)
    for bad, field in (({"tilt_deg": -1}, "conditioning.tilt_deg"), ({"position_m": "1"}, "conditioning.position_m"),
                       ({"strict": 1}, "conditioning.strict"), ({"slack": 1}, "conditioning.slack")):
        with pytest.raises(InvalidInput) as info:
            Tolerances.from_dict(bad)
        assert info.value.field == field


def _noisy_tilted(examples_dir, seed: int = 4, tilt_deg: float = 1.0, sd_m: float = 0.002) -> dict:
    data = json.loads((examples_dir / "tower5.json").read_text())
    rng = np.random.default_rng(seed)
    for b in data["blocks"]:
        b["position"] = [v + rng.normal(0, sd_m) for v in b["position"]]
        phi = rng.uniform(0, 2 * math.pi)
        b["orientation"] = list(tilt_quat(tilt_deg, axis=(math.cos(phi), math.sin(phi), 0.0)))
    return data


@pytest.mark.parametrize("engine", ["mujoco", "pybullet"])
def test_a_perceived_tower_is_answered_with_its_corrections_on_both_engines(examples_dir, engine):
    from stackcause.backends import create_backend
    from stackcause.coordinator.local import run_plan
    from stackcause.coordinator.queries import PLANNERS
    from stackcause.coordinator.requests import Limits

    request = {"tower": _noisy_tilted(examples_dir), "samples": 40, "seed": 1, "backend": engine,
               "sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002}, "physics_only": True}
    with create_backend(engine) as backend:
        answer = run_plan(PLANNERS["stability"](request, Limits(), 25), backend)
        assert answer["p_stable"] == 1.0  # as the clean tower: the tilts and offsets were noise
        report = answer["conditioning"]
        assert len(report["blocks"]) == 5 and report["max_tilt_deg"] == pytest.approx(1.0, abs=1e-3)
        with pytest.raises(InvalidTower, match="tilted 7.00 degrees"):
            PLANNERS["stability"]({**request, "tower": _noisy_tilted(examples_dir, tilt_deg=7.0)}, Limits(), 25)
        strict = {**request, "conditioning": {"strict": True}}
        with pytest.raises(InvalidTower, match="strict"):
            PLANNERS["stability"](strict, Limits(), 25)


def test_the_cli_prints_what_conditioning_changed(examples_dir, tmp_path):
    import subprocess
    import sys

    path = tmp_path / "seen.json"
    path.write_text(json.dumps(_noisy_tilted(examples_dir)))
    out = subprocess.run([sys.executable, "-m", "stackcause.cli", "predict", str(path), "--workers", "1"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "P(stands) = 1" in out.stdout and "observation conditioned (5 blocks corrected" in out.stdout
    assert "laid flat (1.00 deg)" in out.stdout
