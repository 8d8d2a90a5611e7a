"""Where the package's bundled files are: bags, models, config, benchmarks.

A source checkout (editable install) uses the repository itself; a `pip install` finds them under
`<prefix>/share/doe_ros`, a colcon install under the prefix that the ament index (AMENT_PREFIX_PATH) names.
Pure path logic: no ROS import, usable from every layer.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = "doe_ros"


def repo_root() -> Path | None:
    """The source checkout holding this package, when running from one (it has package.xml beside it)."""
    root = Path(__file__).resolve().parents[1]
    return root if (root / "package.xml").is_file() and (root / PACKAGE).is_dir() else None


def share_dirs() -> list[Path]:
    """Candidate folders holding the bundled files, most specific first (checkout, ament index, prefix)."""
    found: list[Path] = []
    root = repo_root()
    if root is not None:
        found.append(root)
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        marker = Path(prefix) / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE
        if prefix and marker.is_file():
            found.append(Path(prefix) / "share" / PACKAGE)
    found.append(Path(sys.prefix) / "share" / PACKAGE)
    unique: list[Path] = []
    for path in found:
        if path.is_dir() and path.resolve() not in [u.resolve() for u in unique]:
            unique.append(path)
    return unique


def find_resource(relative: str) -> Path | None:
    """The first existing `relative` path (e.g. 'bags', 'models/doe_builtin') among share_dirs()."""
    for base in share_dirs():
        candidate = base / relative
        if candidate.exists():
            return candidate
    return None
