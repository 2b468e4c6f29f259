"""The tower file format: what it accepts, and the error each violation gets."""

import json
import math

import pytest

from stackcause.errors import InvalidTower
from stackcause.tower import load_tower, parse_tower

from .towers import aligned


def block(**kw):
    b = {"name": "a", "size": [0.05, 0.05, 0.05], "mass": 0.1, "position": [0.0, 0.0, 0.025]}
    b.update(kw)
    return b


def test_example_files_all_load(examples_dir):
    towers = [p for p in examples_dir.glob("*.json") if p.name != "block.json" and not p.name.startswith("episode")]
    assert len(towers) >= 6
    for path in towers:
        assert load_tower(path).n_blocks >= 1


def test_defaults_for_optional_fields():
    t = parse_tower({"blocks": [block()]})
    assert t.blocks[0].orientation_xyzw == (0.0, 0.0, 0.0, 1.0)
    assert t.blocks[0].friction == 0.5


def test_round_trips_through_dict():
    t = aligned(3)
    assert parse_tower(t.to_dict()) == t


@pytest.mark.parametrize(
    "data, field, words",
    [
        ({}, "tower.blocks", "missing"),
        ({"blocks": []}, "tower.blocks", "at least one"),
        ({"blocks": [block()], "colour": 1}, "tower.colour", "unknown field"),
        ({"blocks": [block(colour="red")]}, "tower.blocks[0].colour", "unknown field"),
        ({"blocks": [{"name": "a", "size": [0.05] * 3, "mass": 0.1}]}, "tower.blocks[0].position", "missing"),
        ({"blocks": [block(size=[0.05, 0.05])]}, "tower.blocks[0].size", "3 numbers"),
        ({"blocks": [block(size="big")]}, "tower.blocks[0].size", "list"),
        ({"blocks": [block(size=[0.05, 0.0, 0.05])]}, "tower.blocks[0].size[1]", "positive"),
        ({"blocks": [block(mass=-1)]}, "tower.blocks[0].mass", "positive"),
        ({"blocks": [block(mass=True)]}, "tower.blocks[0].mass", "number"),
        ({"blocks": [block(mass=math.nan)]}, "tower.blocks[0].mass", "finite"),
        ({"blocks": [block(position=[0, math.inf, 0.025])]}, "tower.blocks[0].position[1]", "finite"),
        ({"blocks": [block(orientation=[0, 0, 0, 2])]}, "tower.blocks[0].orientation", "unit quaternion"),
        ({"blocks": [block(orientation=[0.2, 0, 0, 0.98])]}, "tower.blocks[0].orientation", "faces"),
        ({"blocks": [block(friction=-0.1)]}, "tower.blocks[0].friction", "within"),
        ({"blocks": [block(), block()]}, "tower.blocks[1].name", "duplicate"),
    ],
)
def test_structural_errors_name_the_field(data, field, words):
    with pytest.raises(InvalidTower) as info:
        parse_tower(data)
    assert info.value.field == field
    assert words in info.value.message


def test_blocks_sunk_into_their_support_beyond_the_tolerance_are_rejected():
    with pytest.raises(InvalidTower, match="sinks 15.0 mm into 'a'") as info:
        parse_tower({"blocks": [block(), block(name="b", position=[0.01, 0, 0.06])]})
    assert info.value.field == "tower.blocks[1].position" and info.value.details["limit"] == 0.01


def test_block_floating_beyond_the_tolerance_is_rejected():
    with pytest.raises(InvalidTower, match="floats 15.0 mm above 'a'"):
        parse_tower({"blocks": [block(), block(name="b", position=[0, 0, 0.09])]})


def test_a_block_floating_within_the_tolerance_is_seated_on_its_support():
    t = parse_tower({"blocks": [block(), block(name="b", position=[0, 0, 0.08])]})
    assert t.poses[1, 2] == pytest.approx(0.075)


def test_block_resting_on_nothing_is_rejected():
    with pytest.raises(InvalidTower, match="rests on nothing"):
        parse_tower({"blocks": [block(), block(name="b", position=[0.2, 0, 0.075])]})


def test_block_sunk_into_the_table_beyond_the_tolerance_is_rejected():
    with pytest.raises(InvalidTower, match="sinks 15.0 mm into the table"):
        parse_tower({"blocks": [block(position=[0, 0, 0.01])]})


def test_blocks_must_be_listed_bottom_to_top():
    with pytest.raises(InvalidTower, match="bottom to top"):
        parse_tower({"blocks": [block(name="top", position=[0, 0, 0.075]), block(name="bottom")]})


def test_small_gaps_within_tolerance_are_accepted():
    parse_tower({"blocks": [block(), block(name="b", position=[0, 0, 0.0759])]})


def test_rotated_block_uses_its_rotated_extent():
    # A 0.10 x 0.02 x 0.05 block turned 90 degrees about x lies on its 0.10 x 0.05 face: 2 cm tall.
    s = math.sin(math.pi / 4)
    t = parse_tower({"blocks": [block(size=[0.1, 0.02, 0.05], orientation=[s, 0, 0, s], position=[0, 0, 0.01])]})
    assert t.top_z() == pytest.approx(0.02)


def test_bridge_over_two_pillars_is_a_tower():
    t = parse_tower(
        {
            "blocks": [
                block(name="l", position=[-0.04, 0, 0.025]),
                block(name="r", position=[0.04, 0, 0.025]),
                block(name="slab", size=[0.15, 0.05, 0.02], position=[0, 0, 0.06]),
            ]
        }
    )
    assert t.n_blocks == 3


def test_load_tower_reports_bad_json(tmp_path):
    p = tmp_path / "t.json"
    p.write_text("{not json")
    with pytest.raises(InvalidTower, match="not valid JSON"):
        load_tower(p)


def test_json_schema_matches_the_examples(examples_dir, repo_root):
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((repo_root / "stackcause/schema/tower.schema.json").read_text())
    for path in examples_dir.glob("*.json"):
        if path.name == "block.json" or path.name.startswith("episode"):
            continue
        jsonschema.validate(json.loads(path.read_text()), schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"blocks": [block(mass=0)]}, schema)
