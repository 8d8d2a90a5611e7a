"""DESIGN.md's layering, enforced: imports point downwards, only doe_ros/ros/ touches ROS.

  cli -> eval -> ros -> train -> data -> world -> model

Static checks scan every doe_ros/**/*.py with ast (imports inside functions count too); a subprocess
with rclpy made unimportable proves the package and its non-ROS layers import without ROS.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "doe_ros"
# lowest first; a layer may import itself and what is listed before it
LAYERS = ["model", "world", "data", "train", "ros", "eval", "cli"]
NON_ROS_MODULES = ["doe_ros", "doe_ros.model", "doe_ros.world", "doe_ros.data", "doe_ros.train", "doe_ros.eval",
                   "doe_ros.cli"]

# Makes `import rclpy` (and every rclpy.* submodule) fail as on a machine without ROS.
BLOCK_RCLPY = """
import sys
class _NoRclpy:
    def find_spec(self, name, path=None, target=None):
        if name == "rclpy" or name.startswith("rclpy."):
            raise ImportError(f"No module named {name!r} (blocked by test_layers)")
        return None
sys.meta_path.insert(0, _NoRclpy())
for name in [m for m in sys.modules if m == "rclpy" or m.startswith("rclpy.")]:
    del sys.modules[name]
"""


def python_files() -> list[Path]:
    return sorted(p for p in SRC.rglob("*.py") if "__pycache__" not in p.parts)


def module_name(path: Path, root: Path = REPO) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, root: Path = REPO) -> set[str]:
    """Absolute names of every module `path` imports (relative imports resolved; `from a import b`
    yields both `a` and `a.b`, since b may be a submodule)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    mod = module_name(path, root)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")
                base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")
    return found


def _top(name: str) -> str:
    return name.split(".")[0]


def layer_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "doe_ros" or len(parts) < 2:
        return None
    return parts[1] if parts[1] in LAYERS else None


def violations(rule) -> list[str]:
    """'file: imports X' for every import of every file for which rule(file_module, imported) is true."""
    out = []
    for path in python_files():
        mod = module_name(path)
        for imported in sorted(imports_of(path)):
            if rule(mod, imported):
                out.append(f"{path.relative_to(REPO)}: imports {imported}")
    return out


def test_scan_sees_the_package():
    names = {module_name(p) for p in python_files()}
    assert {"doe_ros", "doe_ros.cli", "doe_ros.errors", "doe_ros.ros.bag_play"} <= names
    # the resolver itself: a relative import from doe_ros/ros/ is doe_ros.errors
    assert "doe_ros.errors" in imports_of(SRC / "ros" / "bag_play.py")


def test_resolver_catches_hidden_and_relative_imports(tmp_path):
    (tmp_path / "doe_ros" / "model").mkdir(parents=True)
    src = tmp_path / "doe_ros" / "model" / "x.py"
    src.write_text("from ..world import sim\nfrom . import vq\ndef f():\n    import rclpy.node\n")
    found = imports_of(src, tmp_path)
    assert {"doe_ros.world", "doe_ros.world.sim", "doe_ros.model.vq", "rclpy.node"} <= found
    assert layer_of("doe_ros.world.sim") == "world" and layer_of("doe_ros") is None


def test_only_the_ros_layer_imports_rclpy():
    bad = violations(lambda mod, imp: _top(imp) == "rclpy" and layer_of(mod) != "ros")
    assert not bad, "rclpy outside doe_ros/ros/ (DESIGN.md: only ros/ imports rclpy):\n" + "\n".join(bad)


def test_model_imports_no_other_layer_and_no_simulator():
    forbidden = {"doe_ros.world", "doe_ros.data", "doe_ros.ros", "doe_ros.train", "doe_ros.eval", "doe_ros.cli"}

    def rule(mod: str, imp: str) -> bool:
        if layer_of(mod) != "model":
            return False
        return _top(imp) in ("highway_env", "gymnasium") or any(imp == f or imp.startswith(f + ".") for f in forbidden)

    bad = violations(rule)
    assert not bad, "doe_ros/model must stay torch-only (DESIGN.md):\n" + "\n".join(bad)


def test_world_never_imports_torch():
    bad = violations(lambda mod, imp: layer_of(mod) == "world" and _top(imp) == "torch")
    assert not bad, "doe_ros/world must not import torch (DESIGN.md):\n" + "\n".join(bad)


def test_imports_only_point_downwards():
    def rule(mod: str, imp: str) -> bool:
        here, there = layer_of(mod), layer_of(imp)
        return here is not None and there is not None and LAYERS.index(there) > LAYERS.index(here)

    bad = violations(rule)
    assert not bad, f"a layer imports one above it (order, lowest first: {LAYERS}):\n" + "\n".join(bad)


def _run_without_rclpy(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCK_RCLPY + code], cwd=REPO, capture_output=True, text=True,
                          timeout=300)


def test_blocker_really_blocks_rclpy():
    proc = _run_without_rclpy("import rclpy")
    assert proc.returncode != 0 and "blocked by test_layers" in proc.stderr


def test_package_and_non_ros_layers_import_without_rclpy():
    code = "\n".join(f"import {m}" for m in NON_ROS_MODULES) + (
        "\nimport sys\nassert not [m for m in sys.modules if m.split('.')[0] == 'rclpy']\nprint('ok')"
    )
    proc = _run_without_rclpy(code)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


@pytest.mark.parametrize("argv", [["--help"], ["info", "--help"]])
def test_cli_parser_builds_without_rclpy(argv):
    # every sub-command module is imported to build the parser: ROS ones must import rclpy lazily
    proc = _run_without_rclpy(f"import sys\nfrom doe_ros.cli import main\nsys.exit(main({argv!r}))")
    assert proc.returncode == 0, proc.stderr
    assert "usage: doe-ros" in proc.stdout
