"""The world model: tokenizers, transformer, sequence format, decoding, checkpoints (torch only)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from doe_ros.model.frame import Frame

if TYPE_CHECKING:
    from doe_ros.model.config import DoeConfig
    from doe_ros.model.world_model import DoeWorldModel

__all__ = ["DoeConfig", "DoeWorldModel", "Frame"]

# Imported on first use: `import doe_ros.model` (for Frame) must not pay for torch and the tokenizers.
_LAZY = {"DoeConfig": "doe_ros.model.config", "DoeWorldModel": "doe_ros.model.world_model"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'doe_ros.model' has no attribute {name!r}")
