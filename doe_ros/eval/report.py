"""Report writer: one Markdown file with tables and PNG figures beside it, plus the JSON the numbers came from."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np


def jsonable(value: Any) -> Any:
    """Numpy and NaN/inf-free structure for strict JSON (non-finite floats become None)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: str | Path, data: Any) -> Path:
    """Strict, indented, key-sorted JSON."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(data), indent=2, sort_keys=True, allow_nan=False) + "\n", encoding="utf-8")
    return path


def fmt(value: Any, digits: int = 3) -> str:
    """A table cell: numbers rounded, None/NaN as an em dash."""
    if value is None:
        return "—"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return "—" if not math.isfinite(value) else f"{value:.{digits}f}"
    return str(value).replace("|", "\\|").replace("\n", " ")


class MarkdownReport:
    """Collects sections, tables and figures; `save()` writes `report.md` into `folder`."""

    def __init__(self, folder: str | Path, title: str, name: str = "report.md"):
        """Start a report titled `title` in `folder` (created)."""
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / name
        self.lines: list[str] = [f"# {title}", ""]
        self.figures: list[Path] = []

    def heading(self, text: str, level: int = 2) -> None:
        """A section heading."""
        self.lines += ["#" * level + " " + text, ""]

    def text(self, text: str) -> None:
        """A paragraph."""
        self.lines += [text, ""]

    def bullets(self, items: Sequence[str]) -> None:
        """A bullet list."""
        self.lines += [f"- {item}" for item in items] + [""]

    def table(self, header: Sequence[str], rows: Sequence[Sequence[Any]], digits: int = 3) -> None:
        """A Markdown table; cells go through `fmt`."""
        self.lines.append("| " + " | ".join(header) + " |")
        self.lines.append("|" + "|".join("---" for _ in header) + "|")
        for row in rows:
            self.lines.append("| " + " | ".join(fmt(c, digits) for c in row) + " |")
        self.lines.append("")

    def figure(self, fig, name: str, caption: str = "") -> Path:
        """Save a matplotlib figure as `name`.png beside the report and reference it."""
        import matplotlib.pyplot as plt

        path = self.folder / f"{name}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        self.figures.append(path)
        self.lines += [f"![{caption or name}]({path.name})", ""]
        if caption:
            self.lines += [f"*{caption}*", ""]
        return path

    def save(self) -> Path:
        """Write the Markdown file; returns its path."""
        self.path.write_text("\n".join(self.lines).rstrip() + "\n", encoding="utf-8")
        return self.path
