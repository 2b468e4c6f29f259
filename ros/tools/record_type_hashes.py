"""Record the RIHS01 type hashes of ros/stackcause_interfaces with ROS's own generator.

This runs what ``colcon build`` runs for the hashes, without ROS installed: rosidl_adapter turns each
.msg/.srv/.action file into .idl, and rosidl_generator_type_description hashes the .idl files against the
type descriptions of the dependency packages as their build farm generated them (share/<pkg>/**/*.json,
taken from the ros-<pkg> wheels on PyPI). The result is written to
ros/stackcause_interfaces/type_hashes.json, which the tests hold the served hashes to.

Run it through ros/tools/record_type_hashes.sh (a throwaway venv with the upstream packages).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

from rosidl_adapter.action import convert_action_to_idl
from rosidl_adapter.msg import convert_msg_to_idl
from rosidl_adapter.srv import convert_srv_to_idl
from rosidl_generator_type_description import generate_type_hash

DEPENDENCIES = ("builtin_interfaces", "std_msgs", "geometry_msgs", "action_msgs", "unique_identifier_msgs",
                "service_msgs")
CONVERTERS = {".msg": convert_msg_to_idl, ".srv": convert_srv_to_idl, ".action": convert_action_to_idl}


def main(package_dir: Path, share_dir: Path, out: Path, command: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        idl_dir, json_dir = tmp_path / "idl", tmp_path / "json"
        tuples = []
        for folder in ("msg", "srv", "action"):
            for path in sorted((package_dir / folder).iterdir()):
                idl = CONVERTERS[path.suffix](package_dir, package_dir.name, Path(folder) / path.name, idl_dir)
                tuples.append(f"{idl_dir}:{idl.relative_to(idl_dir)}")
        args = {
            "package_name": package_dir.name,
            "output_dir": str(json_dir),
            "idl_tuples": tuples,
            "include_paths": [f"{pkg}:{share_dir / pkg}" for pkg in DEPENDENCIES],
        }
        args_file = tmp_path / "args.json"
        args_file.write_text(json.dumps(args))
        hashes: dict[str, str] = {}
        for generated in generate_type_hash(str(args_file)):
            for entry in json.loads(Path(generated).read_text())["type_hashes"]:
                hashes[entry["type_name"]] = entry["hash_string"]
    versions = subprocess.run([sys.executable, "-m", "pip", "list", "--format=freeze"], capture_output=True,
                              text=True, check=True).stdout.split()
    record = {
        "comment": "RIHS01 type hashes of stackcause_interfaces and the types it uses, as ROS's rosidl generator "
                   "computes them at colcon build time. Regenerate after any change to the interface files.",
        "command": command,
        "generator": sorted(v for v in versions if v.startswith(("ros-rosidl", "empy", "lark"))),
        "hashes": dict(sorted(hashes.items())),
    }
    out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"{len(hashes)} hashes written to {out}")


if __name__ == "__main__":
    main(Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve(), Path(sys.argv[3]).resolve(), sys.argv[4])
