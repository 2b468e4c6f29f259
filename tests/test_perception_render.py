"""Perception on real images: towers rendered with their markers (PyBullet's TinyRenderer, CPU), detected with
OpenCV's ArUco/AprilTag detector and reconstructed. Nothing is mocked. Images are 800 x 600, one render each
(about half a second)."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cv2")
pytest.importorskip("pybullet")

from stackcause.errors import BlockNotSeen, InvalidCamera, MarkersDisagree, NoTableBoard, UnknownMarker  # noqa: E402
from stackcause.perception import Intrinsics, ReconstructionOptions, load_camera, load_catalog, parse_catalog, perceive  # noqa: E402
from stackcause.perception import synthetic as syn  # noqa: E402
from stackcause.perception.detection import detect_markers  # noqa: E402
from stackcause.perception.frames import Transform  # noqa: E402
from stackcause.perception.rendering import Renderer, orbit  # noqa: E402
from stackcause import geometry  # noqa: E402

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "perception"
POSITION_TOLERANCE_M = 0.003
YAW_TOLERANCE_DEG = 3.0  # one side marker seen from 0.6 m at f = 700 px gives yaw to 1-2 degrees (docs/perception.md)


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(EXAMPLES / "catalog.json")


@pytest.fixture(scope="module")
def camera():
    cam = load_camera(EXAMPLES / "camera.json")
    return dataclasses.replace(cam, intrinsics=Intrinsics(800, 600, 700.0, 700.0, 401.0, 298.5))


@pytest.fixture(scope="module")
def renderer(camera):
    with Renderer(camera.intrinsics, supersample=1) as r:
        yield r


def yaw_error_deg(got, want) -> float:
    r = geometry.quat_to_matrix(np.array(got.orientation_xyzw)) @ geometry.quat_to_matrix(np.array(want.orientation_xyzw)).T
    return math.degrees(math.atan2(r[1, 0], r[0, 0]))


def assert_close(tower, truth):
    got = {b.name: b for b in tower.blocks}
    assert set(got) == {b.name for b in truth.blocks}
    for want in truth.blocks:
        b = got[want.name]
        err = np.array(b.position_m) - np.array(want.position_m)
        assert np.linalg.norm(err) < POSITION_TOLERANCE_M, (want.name, err)
        assert abs(yaw_error_deg(b, want)) < YAW_TOLERANCE_DEG, (want.name, yaw_error_deg(b, want))


def test_the_renderer_puts_markers_where_the_camera_model_projects_them(renderer, camera, catalog):
    board = camera.board
    pose = orbit(0.6, -90, 55, (0, 0, 0))
    image = renderer.render(syn.seated([syn.placed(catalog, "red", 0.4, 0.4)]), catalog, pose, board)
    offsets = []
    for d in detect_markers(image, [board.dictionary]):
        offsets.append(d.corners_px - camera.intrinsics.project(pose.inverse().apply(board.corners_table(d.key.id))))
    offsets = np.concatenate(offsets)
    assert len(offsets) >= 4 * 20
    assert np.all(np.abs(offsets.mean(axis=0)) < 0.1)  # no half-pixel convention error between the two
    assert np.sqrt(np.mean(offsets**2)) < 0.6


@pytest.mark.parametrize("make, view", [
    (lambda c: syn.column(c, ["red", "green", "blue"], [(0, 0), (0.01, 0.004), (0.014, -0.003)], [0.1, -0.3, 0.5]),
     (0.6, -70, 35)),
    (syn.bridge, (0.65, -110, 35)),
    (syn.brick_on_side, (0.6, -60, 38)),
    (syn.side_by_side, (0.7, -100, 40)),
], ids=["column", "bridge", "brick-on-its-side", "side-by-side"])
def test_rendered_towers_are_reconstructed_within_3_mm(make, view, renderer, camera, catalog):
    truth = make(catalog)
    image = renderer.render(truth, catalog, orbit(*view, (0, 0, 0.05)), camera.board)
    seen = perceive(image, camera, catalog, ReconstructionOptions(absent=syn.absent(catalog, truth)))
    assert_close(seen.tower, truth)
    assert "table board" in seen.reconstruction.view.source
    rests = {b.name: set(b.rests_on) for b in seen.reconstruction.blocks}
    truth_rests = _rests(truth)
    assert rests == truth_rests
    # listed bottom to top: every block's supports come before it
    names = [b.name for b in seen.tower.blocks]
    for b in seen.reconstruction.blocks:
        assert all(s == "table" or names.index(s) < names.index(b.name) for s in b.rests_on)


def _rests(tower):
    from stackcause.equilibrium import supports

    names = [b.name for b in tower.blocks]
    return {names[i]: {"table" if j is None else names[j] for j in s} for i, s in enumerate(supports(tower))}


def test_given_extrinsics_and_lens_distortion(catalog, camera):
    distorted = dataclasses.replace(camera.intrinsics, distortion=(-0.12, 0.05, 0.0, 0.0, 0.0))
    pose = orbit(0.6, -80, 40, (0, 0, 0.05))
    truth = syn.brick_on_side(catalog)
    with Renderer(distorted, supersample=1) as r:
        image = r.render(truth, catalog, pose, camera.board)
    cam = dataclasses.replace(camera, intrinsics=distorted, table_from_camera=pose)
    seen = perceive(image, cam, catalog, ReconstructionOptions(absent=syn.absent(catalog, truth)))
    assert seen.reconstruction.view.source == "the camera file"
    assert_close(seen.tower, truth)


def test_an_occluded_block_is_named_not_dropped(renderer, camera, catalog):
    truth = syn.bridge(catalog)
    # end-on, 'red' hides behind 'green'
    image = renderer.render(truth, catalog, orbit(1.0, 20, 45, (0, 0, 0.05)), camera.board)
    with pytest.raises(BlockNotSeen) as err:
        perceive(image, camera, catalog, ReconstructionOptions(absent=syn.absent(catalog, truth)))
    assert err.value.details["blocks"] == ["red"]


def test_a_block_seen_by_one_far_side_marker_is_never_seated_on_the_table_beside_its_support(catalog):
    # bench.perception seed 1, 1 m, 42.5 degrees elevation: 'yellow' shows one side marker, whose other pose,
    # moved along the line of sight, put it on the table 50 mm away (and 'purple' with it). Resting there passes
    # through 'orange'; its level is not read from the marker's depth any more, and what is left is refused as
    # ambiguous rather than answered wrong.
    from stackcause.errors import PerceptionError
    from stackcause.perception.rendering import ImageEffects
    from stackcause.tower import parse_tower

    def cube(name, x, y, z, qz, qw):
        return {"name": name, "size": [0.05] * 3, "mass": 0.1, "friction": 0.5, "position": [x, y, z],
                "orientation": [0.0, 0.0, qz, qw]}

    truth = parse_tower({"blocks": [cube("orange", 0.0, 0.0, 0.025, 0.131367, 0.991334),
                                    cube("yellow", -0.002325, -0.007117, 0.075, 0.042660, 0.999090),
                                    cube("purple", 0.003683, -0.012387, 0.125, 0.486474, 0.873695)]})
    camera = load_camera(EXAMPLES / "camera.json")
    with Renderer(camera.intrinsics, supersample=2) as r:
        image = r.render(truth, catalog, orbit(1.0, 68.26685596094913, 42.51247507579048, (0, 0, 0.075)), camera.board,
                         ImageEffects(0.5, 2.0, seed=1010))
    try:
        seen = perceive(image, camera, catalog, ReconstructionOptions(absent=syn.absent(catalog, truth)))
    except PerceptionError as exc:
        assert "ambiguous" in str(exc) and exc.details["block"] == "yellow"
    else:
        assert_close(seen.tower, truth)


def test_a_marker_on_no_catalogue_block_is_an_error(renderer, camera, catalog):
    truth = syn.side_by_side(catalog)
    image = renderer.render(truth, catalog, orbit(0.7, -100, 40, (0, 0, 0.05)), camera.board)
    data = catalog.to_dict()
    data["blocks"] = [b for b in data["blocks"] if b["name"] != "orange"]
    smaller = parse_catalog(data)
    with pytest.raises(UnknownMarker) as err:
        perceive(image, camera, smaller, ReconstructionOptions(absent=syn.absent(smaller, truth)))
    assert any(m.startswith("DICT_4X4_50 #1") for m in err.value.details["markers"])


def test_markers_that_disagree_with_the_catalogue_are_named(renderer, camera, catalog):
    truth = syn.side_by_side(catalog)
    image = renderer.render(truth, catalog, orbit(0.6, -100, 40, (0, 0, 0.05)), camera.board)
    data = copy.deepcopy(catalog.to_dict())
    for b in data["blocks"]:
        if b["name"] == "orange":
            for m in b["markers"]:
                if m["face"] == "+z":
                    m["rotation_deg"] = 90.0  # the catalogue says it was stuck on turned a quarter
    with pytest.raises(MarkersDisagree) as err:
        perceive(image, camera, parse_catalog(data), ReconstructionOptions(absent=syn.absent(catalog, truth)))
    assert err.value.details["block"] == "orange"


def test_no_board_in_view_and_no_extrinsics(renderer, camera, catalog):
    truth = syn.side_by_side(catalog)
    image = renderer.render(truth, catalog, orbit(0.7, -100, 40, (0, 0, 0.05)), board=None)
    with pytest.raises(NoTableBoard) as err:
        perceive(image, camera, catalog, ReconstructionOptions(absent=syn.absent(catalog, truth)))
    assert "table_from_camera" in err.value.message


def test_an_image_of_another_size_than_the_calibration(camera, catalog):
    with pytest.raises(InvalidCamera) as err:
        perceive(np.zeros((480, 640, 3), dtype=np.uint8), camera, catalog)
    assert "640 x 480" in err.value.message


def test_apriltag_markers_on_blocks(catalog, camera, renderer):
    data = catalog.to_dict()
    for b in data["blocks"]:
        for m in b["markers"]:
            m["dictionary"] = "DICT_APRILTAG_36H11"
            m["id"] += 100  # clear of the board's ids
    tags = parse_catalog(data)
    truth = syn.brick_on_side(tags)
    image = renderer.render(truth, tags, orbit(0.55, -60, 38, (0, 0, 0.05)), camera.board)
    seen = perceive(image, camera, tags, ReconstructionOptions(absent=syn.absent(tags, truth)))
    assert_close(seen.tower, truth)


def test_static_verdict_from_the_image_equals_the_truth(renderer, camera, catalog):
    from stackcause.equilibrium import static_margin

    truth = syn.column(catalog, ["red", "green", "blue"], [(0, 0), (0.012, 0.0), (0.024, 0.0)], [0.0, 0.0, 0.0])
    image = renderer.render(truth, catalog, orbit(0.6, -70, 35, (0, 0, 0.05)), camera.board)
    seen = perceive(image, camera, catalog, ReconstructionOptions(absent=syn.absent(catalog, truth)))
    margin = static_margin(truth)
    assert margin > 3 * 0.001
    assert static_margin(seen.tower) > 0
    assert abs(static_margin(seen.tower) - margin) < POSITION_TOLERANCE_M


def test_perceive_command_writes_a_tower_and_a_picture(tmp_path):
    from stackcause.cli import main
    from stackcause.tower import load_tower

    out, plot = tmp_path / "tower.json", tmp_path / "seen.png"
    rc = main(["perceive", str(EXAMPLES / "bridge.png"), "--camera", str(EXAMPLES / "camera.json"), "--catalog",
               str(EXAMPLES / "catalog.json"), "--absent", "orange", "purple", "yellow", "brick", "--out", str(out),
               "--plot", str(plot)])
    assert rc == 0
    tower = load_tower(out)
    truth = load_tower(EXAMPLES / "bridge-truth.json")
    assert_close(tower, truth)
    assert plot.stat().st_size > 10_000


def test_perceive_command_fails_clearly_when_a_block_is_missing(capsys):
    from stackcause.cli import main

    rc = main(["perceive", str(EXAMPLES / "bridge.png"), "--camera", str(EXAMPLES / "camera.json"), "--catalog",
               str(EXAMPLES / "catalog.json")])
    assert rc == 1
    err = capsys.readouterr().err
    assert "not seen" in err and "'orange'" in err and "'brick'" in err


@pytest.mark.farm
def test_predict_from_an_image_equals_predict_from_the_true_tower(capsys):
    from stackcause.cli import main

    args = ["--camera", str(EXAMPLES / "camera.json"), "--catalog", str(EXAMPLES / "catalog.json"), "--absent",
            "orange", "purple", "yellow", "brick", "--samples", "20", "--sensor-sigma", "0.001", "--workers", "1",
            "--json"]
    assert main(["predict", str(EXAMPLES / "bridge.png"), str(EXAMPLES / "bridge-truth.json"), *args]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    image, truth = lines
    assert image["perception"]["blocks"] and image["p_stable"] == truth["p_stable"] == 1.0


def test_transform_chain_reads_right_to_left():
    a = Transform(np.eye(3), np.array([1.0, 0, 0]))
    b = Transform(geometry.quat_to_matrix(geometry.yaw_quat(np.array(math.pi / 2))), np.zeros(3))
    assert np.allclose((a @ b).apply(np.array([1.0, 0, 0])), [1.0, 1.0, 0.0])
