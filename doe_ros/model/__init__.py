"""The world model: tokenizers, transformer, sequence format, decoding, checkpoints (torch only)."""

from doe_ros.model.frame import Frame

__all__ = ["Frame"]
