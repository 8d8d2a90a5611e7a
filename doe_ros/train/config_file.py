"""Train configs from JSON files: one reader with clear errors, shared by every stage's `--config`."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from doe_ros.errors import UserError


def read_json(path: str | Path, what: str) -> Any:
    """The JSON in `path`; a missing file or bad JSON is a UserError naming `what` and the path."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{what} {path}: file not found") from None
    except json.JSONDecodeError as e:
        raise UserError(f"{what} {path}: not JSON ({e})") from None


def load_config(cls, path: str | Path | None, what: str, overrides: dict[str, Any]):
    """`cls()`, or `cls.from_dict` of the JSON file `path` if given, with the non-None `overrides` applied.

    A value the config's own checks reject (their ValueError) is a UserError naming `what` and the file.
    """
    try:
        base = cls() if path is None else cls.from_dict(read_json(path, what))
        return replace(base, **{k: v for k, v in overrides.items() if v is not None})
    except ValueError as e:
        raise UserError(f"{what}{'' if path is None else f' {path}'}: {e}") from None
