"""Perception's formats and pure core: catalogue, camera file, marker geometry, reconstruction from marker poses."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from stackcause.errors import (BlockNotSeen, InvalidCamera, InvalidCatalog, MarkersDisagree, NoTableBoard,
                               PerceptionError, UnknownMarker)
from stackcause.perception import (ReconstructionOptions, View, load_camera, load_catalog, parse_camera, parse_catalog,
                                   parse_marker_poses, reconstruct)
from stackcause.perception import synthetic as syn
from stackcause.perception.catalog import FACES
from stackcause.perception.frames import Transform, fit_rigid, matrix_to_quat, rotation_from_rotvec
from stackcause.perception.markers import MarkerSighting, PoseCandidate, marker_poses_to_dict
from stackcause.perception.reconstruction import table_from_board_markers
from stackcause.perception.rendering import orbit

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "perception"


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(EXAMPLES / "catalog.json")


@pytest.fixture(scope="module")
def camera():
    return load_camera(EXAMPLES / "camera.json")


def catalog_data() -> dict:
    return json.loads((EXAMPLES / "catalog.json").read_text())


def camera_data() -> dict:
    return json.loads((EXAMPLES / "camera.json").read_text())


def sightings_of(tower, catalog, camera_pose: Transform) -> list[MarkerSighting]:
    """Exact marker poses (camera frame) of every catalogue marker of the tower's blocks."""
    out = []
    camera_from_table = camera_pose.inverse()
    for b in tower.blocks:
        spec = catalog.block_named(b.name)
        table_from_block = Transform.from_pose(b.position_m, b.orientation_xyzw)
        for m in spec.markers:
            pose = camera_from_table @ table_from_block @ m.block_from_marker(spec.size_m)
            out.append(MarkerSighting(m.key, (PoseCandidate(pose),)))
    return out


# -- frames and marker geometry ------------------------------------------------------------------------------


def test_quaternion_round_trip_and_rigid_fit():
    rng = np.random.default_rng(3)
    for _ in range(20):
        r = rotation_from_rotvec(rng.normal(size=3))
        q = matrix_to_quat(r)
        assert np.allclose(Transform.from_pose([0, 0, 0], q).rotation, r, atol=1e-12)
        t = Transform(r, rng.normal(size=3))
        pts = rng.normal(size=(6, 3))
        fit = fit_rigid(pts, t.apply(pts))
        assert np.allclose(fit.rotation, r, atol=1e-9) and np.allclose(fit.translation_m, t.translation_m, atol=1e-9)


@pytest.mark.parametrize("face", sorted(FACES))
def test_marker_frames_sit_on_their_face_facing_out(face):
    u, v, n = (np.array(a, dtype=float) for a in FACES[face])
    assert np.allclose(np.cross(u, v), n)
    spec = parse_catalog({"dictionary": "4x4_50", "marker_side_m": 0.02, "blocks": [
        {"name": "b", "size": [0.04, 0.06, 0.08], "mass": 0.1, "markers": [{"id": 1, "face": face}]}]})
    m = spec.blocks[0].markers[0]
    pose = m.block_from_marker((0.04, 0.06, 0.08))
    assert np.allclose(pose.rotation[:, 2], n)  # marker z = outward normal
    assert np.allclose(pose.rotation[:, 1], v)  # its top edge along v
    assert math.isclose(float(n @ pose.translation_m), float(np.abs(n) @ np.array([0.02, 0.03, 0.04])))  # on the face, outside


# -- the catalogue and the camera file -------------------------------------------------------------------------


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["blocks"][0]["markers"][0].update(id=50), "catalog.blocks[0].markers[0].id"),
    (lambda d: d.update(dictionary="DICT_9X9_50"), "catalog.dictionary"),
    (lambda d: d["blocks"][0]["markers"][0].update(face="top"), "catalog.blocks[0].markers[0].face"),
    (lambda d: d["blocks"][0]["markers"][0].update(position=[0.02, 0.0]), "catalog.blocks[0].markers[0].position"),
    (lambda d: d["blocks"][1]["markers"][0].update(id=0), "catalog.blocks[1].markers[0].id"),
    (lambda d: d["blocks"][0].update(markers=[]), "catalog.blocks[0].markers"),
    (lambda d: d["blocks"][0].update(mass=-1), "catalog.blocks[0].mass"),
    (lambda d: d["blocks"][0].update(colour="not a colour"), "catalog.blocks[0].colour"),
    (lambda d: d["blocks"][0]["markers"].append({"id": 49, "face": "+z", "position": [0.005, 0.0]}),
     "catalog.blocks[0].markers[5].position"),
    (lambda d: d["blocks"][0].update(weight=1), "catalog.blocks[0].weight"),
])
def test_bad_catalogues_are_refused_naming_the_field(edit, field):
    data = catalog_data()
    edit(data)
    with pytest.raises(InvalidCatalog) as err:
        parse_catalog(data)
    assert err.value.field == field


@pytest.mark.parametrize("edit, field, words", [
    (lambda d: d["intrinsics"].update(fx=-910.0), "camera.intrinsics.fx", "positive"),
    (lambda d: d["intrinsics"].update(fx=0.91), "camera.intrinsics.fx", "field of view"),
    (lambda d: d["intrinsics"].update(cx=1500.0), "camera.intrinsics.cx", "outside"),
    (lambda d: d["intrinsics"].update(fy=300.0), "camera.intrinsics.fy", "unequal"),
    (lambda d: d.update(distortion=[0.1, 0.2, 0.0]), "camera.distortion", "0, 4, 5"),
    (lambda d: d.update(distortion=[-2.0, 0.0, 0.0, 0.0, 0.0]), "camera.distortion", "folds"),
    (lambda d: d.update(image_size=[0, 720]), "camera.image_size[0]", "pixels"),
    (lambda d: d.pop("board"), "camera.table_from_camera", "board"),
    (lambda d: d.update(table_from_camera={"position": [0, 0, -0.5], "orientation": [0, 0, 0, 1]}),
     "camera.table_from_camera.position", "below the table"),
    (lambda d: d["board"].update(first_id=580), "camera.board.ids", "holds ids"),
])
def test_impossible_cameras_are_refused_naming_the_field(edit, field, words):
    data = camera_data()
    edit(data)
    with pytest.raises(InvalidCamera) as err:
        parse_camera(data)
    assert err.value.field == field
    assert words in err.value.message


def test_example_files_match_their_schemas():
    jsonschema = pytest.importorskip("jsonschema")
    schemas = Path(__file__).resolve().parent.parent / "stackcause" / "schema"
    for schema, example in (("catalog", "catalog.json"), ("camera", "camera.json"), ("markers", "markers.json")):
        jsonschema.validate(json.loads((EXAMPLES / example).read_text()),
                            json.loads((schemas / f"{schema}.schema.json").read_text()))


# -- reconstruction from marker poses (no image) -----------------------------------------------------------------


@pytest.mark.parametrize("make", [syn.bridge, syn.brick_on_side, syn.side_by_side])
def test_exact_marker_poses_give_back_the_true_tower(make, catalog, camera):
    truth = make(catalog)
    pose = orbit(0.7, -100, 40)
    sightings = sightings_of(truth, catalog, pose)
    rec = reconstruct(sightings, catalog, View(pose, "test"), ReconstructionOptions(absent=syn.absent(catalog, truth)))
    by_name = {b.name: b for b in rec.tower.blocks}
    for b in truth.blocks:
        assert np.allclose(by_name[b.name].position_m, b.position_m, atol=1e-6)
    assert not rec.conditioning.corrections
    rests = {b.name: set(b.rests_on) for b in rec.blocks}
    if make is syn.bridge:
        assert rests["plank"] == {"red", "green"} and rests["blue"] == {"plank"}
    if make is syn.brick_on_side:
        assert rests["brick"] == {"table"} and rests["orange"] == {"brick"}


def test_marker_pose_file_in_the_camera_frame_with_board_markers_finds_the_table(catalog, camera):
    truth = syn.brick_on_side(catalog)
    pose = orbit(0.8, -60, 50)
    board = camera.board
    board_sightings = [MarkerSighting(k, (PoseCandidate(pose.inverse() @ Transform(np.eye(3), board.marker_centre(i))),))
                       for i, k in enumerate(board.keys())]
    data = marker_poses_to_dict(sightings_of(truth, catalog, pose) + board_sightings, frame="camera")
    markers = parse_marker_poses(json.loads(json.dumps(data)))
    fit, how = table_from_board_markers(markers.sightings, board)
    assert np.allclose(fit.translation_m, pose.translation_m, atol=1e-9)
    from stackcause.perception.detection import perceive_marker_poses

    cam = parse_camera({**camera_data()})
    seen = perceive_marker_poses(markers, cam, catalog, ReconstructionOptions(absent=syn.absent(catalog, truth)))
    assert "table board" in seen.reconstruction.view.source
    for got, want in zip(sorted(seen.tower.blocks, key=lambda b: b.name), sorted(truth.blocks, key=lambda b: b.name)):
        assert np.allclose(got.position_m, want.position_m, atol=1e-6)


def test_an_unknown_marker_is_an_error_naming_it(catalog):
    truth = syn.side_by_side(catalog)
    pose = orbit(0.7, -100, 40)
    sightings = sightings_of(truth, catalog, pose)
    stray = MarkerSighting(type(sightings[0].key)("DICT_4X4_50", 49), sightings[0].candidates)
    with pytest.raises(UnknownMarker) as err:
        reconstruct(sightings + [stray], catalog, View(pose, "test"), ReconstructionOptions(absent=syn.absent(catalog, truth)))
    assert "DICT_4X4_50 #49" in err.value.message
    rec = reconstruct(sightings + [stray], catalog, View(pose, "test"),
                      ReconstructionOptions(absent=syn.absent(catalog, truth), ignore_unknown=True))
    assert rec.ignored == ("DICT_4X4_50 #49",)


def test_a_block_not_seen_is_named_and_never_silently_left_out(catalog):
    truth = syn.side_by_side(catalog)
    pose = orbit(0.7, -100, 40)
    hidden = [s for s in sightings_of(truth, catalog, pose) if catalog.marker_index()[s.key][0].name != "purple"]
    with pytest.raises(BlockNotSeen) as err:
        reconstruct(hidden, catalog, View(pose, "test"), ReconstructionOptions(absent=syn.absent(catalog, truth)))
    assert err.value.details["blocks"] == ["purple"]
    assert "'purple'" in err.value.message
    # said to be out of view, it is left out and the answer says so; said so but seen, it is an error
    absent = syn.absent(catalog, truth) + ("purple",)
    rec = reconstruct(hidden, catalog, View(pose, "test"), ReconstructionOptions(absent=absent))
    assert "purple" in rec.absent and "purple" not in [b.name for b in rec.tower.blocks]
    with pytest.raises(PerceptionError) as err:
        reconstruct(sightings_of(truth, catalog, pose), catalog, View(pose, "test"), ReconstructionOptions(absent=absent))
    assert err.value.field == "absent" and "is seen" in err.value.message


def test_markers_of_one_block_that_disagree_are_named(catalog):
    truth = syn.side_by_side(catalog)
    pose = orbit(0.7, -100, 40)
    sightings = sightings_of(truth, catalog, pose)
    turned = []
    for s in sightings:
        if s.key.id == 15:  # orange's +z marker, turned a quarter on its face
            c = s.candidates[0].camera_from_marker
            s = MarkerSighting(s.key, (PoseCandidate(c @ Transform(rotation_from_rotvec(np.array([0, 0, math.pi / 2])),
                                                                     np.zeros(3))),))
        turned.append(s)
    with pytest.raises(MarkersDisagree) as err:
        reconstruct(turned, catalog, View(pose, "test"), ReconstructionOptions(absent=syn.absent(catalog, truth)))
    assert err.value.details["block"] == "orange"
    assert "DICT_4X4_50 #15" in err.value.details["markers"]


def test_too_few_board_markers_without_extrinsics_is_no_table_board(catalog, camera):
    with pytest.raises(NoTableBoard) as err:
        table_from_board_markers([], camera.board)
    assert "at least 3" in err.value.message


def test_absent_names_must_be_catalogue_blocks(catalog):
    with pytest.raises(PerceptionError) as err:
        reconstruct([], catalog, View(Transform.identity(), "test"), ReconstructionOptions(absent=("nosuch",)))
    assert err.value.field == "absent"


def test_catalogue_copy_is_independent():
    data = catalog_data()
    before = copy.deepcopy(data)
    parse_catalog(data)
    assert data == before
