"""Open rosbag2 bags (MCAP or sqlite3) with rosbags, with one clear error per bad input.

No rclpy here: the data layer's episode reader and the ROS layer's play/info tools share it. Every
problem a user can cause (missing path, a folder that is not a bag, a truncated file, an unsupported
storage) is a `UserError` naming the bag and what was expected.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from rosbags.rosbag2 import Reader
from rosbags.rosbag2.errors import ReaderError

from doe_ros.errors import UserError

EXPECTED = "a rosbag2 folder with metadata.yaml (MCAP or sqlite3), or a .mcap/.db3 file"


def _check_path(path: Path) -> None:
    if not path.exists():
        raise UserError(f"bag {str(path)!r} does not exist; expected {EXPECTED}")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise UserError(f"{str(path)!r} is not a rosbag2 bag: it has no metadata.yaml; expected {EXPECTED}")
    if path.is_file() and path.suffix not in (".mcap", ".db3"):
        raise UserError(f"{str(path)!r} is not a bag file: unknown suffix {path.suffix!r}; expected {EXPECTED}")


def _reader_error(path: Path, err: Exception) -> UserError:
    text = str(err).replace("; please report issue", "").rstrip(".")
    if text.startswith("Storage plugin"):
        return UserError(f"cannot read bag {str(path)!r}: {text}; expected storage 'mcap' or 'sqlite3'")
    if "magic" in text.lower():
        text += " (truncated, still being written, or not an MCAP file)"
    return UserError(f"cannot read bag {str(path)!r}: {text}; expected {EXPECTED}")


@contextmanager
def open_bag(path: str | Path) -> Iterator[Reader]:
    """An open rosbags Reader for `path`; bad input raises UserError (also while reading messages)."""
    path = Path(path)
    _check_path(path)
    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, OSError, KeyError, ValueError) as err:
        raise _reader_error(path, err) from None
    try:
        yield reader
    except ReaderError as err:
        raise _reader_error(path, err) from None
    finally:
        reader.close()
