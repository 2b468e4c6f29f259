"""Reading the project's JSON files (towers, episodes, blocks, cameras, catalogues, marker poses)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .errors import InvalidInput


def read_json(path: str | Path, *, field: str, error: type[InvalidInput] = InvalidInput) -> Any:
    """A JSON file's content; an unreadable or malformed file raises ``error`` naming the file and ``field``."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except OSError as exc:
        raise error(f"cannot read {path}: {exc.strerror}", field=field) from None
    except json.JSONDecodeError as exc:
        raise error(f"{path} is not valid JSON: {exc.msg} at line {exc.lineno}", field=field) from None
    except UnicodeDecodeError as exc:
        raise error(f"{path} is not a text file: {exc.reason}", field=field) from None
