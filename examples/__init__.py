"""The example towers, blocks and episodes, shipped with stackcause as package data.

``stackcause examples`` lists them and ``stackcause examples --copy DIR`` copies
them; :func:`path` finds one by name from any folder, after any install.
"""

from __future__ import annotations

import json
import shutil
from importlib import resources
from pathlib import Path
from typing import Any

from stackcause.errors import InvalidInput


def folder() -> Path:
    """The folder the example files are installed in."""
    return Path(str(resources.files(__name__)))


def names() -> list[str]:
    """File names of every example, sorted."""
    return sorted(p.name for p in folder().glob("*.json"))


def path(name: str) -> Path:
    """The installed file of example ``name`` (``"tower5"`` or ``"tower5.json"``)."""
    file = name if name.endswith(".json") else f"{name}.json"
    found = folder() / file
    if not found.is_file():
        raise InvalidInput(f"no example named {name!r}; examples: {', '.join(names())}", field="example")
    return found


def kind(data: Any) -> str:
    """What an example file holds: a tower, an episode (docs/explain.md) or a block to place."""
    if isinstance(data, dict) and "blocks" in data:
        return "tower"
    if isinstance(data, dict) and "outcome" in data:
        return "episode"
    return "block"


def catalogue() -> list[dict[str, Any]]:
    """``[{"name", "kind", "blocks", "description"}]`` for every example."""
    out = []
    for name in names():
        data = json.loads((folder() / name).read_text())
        what = kind(data)
        tower = data if what == "tower" else data.get("tower", {}) if what == "episode" else {}
        out.append({"name": name, "kind": what, "blocks": len(tower.get("blocks", [])) or None,
                    "description": data.get("description", "")})
    return out


def copy_to(destination: str | Path, *, overwrite: bool = False) -> list[Path]:
    """Copy every example into ``destination`` (created if missing); refuses to overwrite unless told."""
    destination = Path(destination)
    destination.mkdir(parents=True, exist_ok=True)
    existing = [n for n in names() if (destination / n).exists()]
    if existing and not overwrite:
        raise InvalidInput(
            f"{destination} already holds {', '.join(existing)}; pass --force to overwrite", field="copy"
        )
    return [Path(shutil.copyfile(folder() / n, destination / n)) for n in names()]
