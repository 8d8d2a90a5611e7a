"""Training logs: one CSV row and one JSON line per logged event, plus a one-line console message."""

from __future__ import annotations

import csv
import json
import logging
import math
from pathlib import Path

log = logging.getLogger("doe_ros.train")


def setup_logging(verbose: bool = True) -> None:
    """Plain `doe-ros train: ...` lines on stderr (tqdm owns the bottom line)."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="doe-ros train: %(message)s")


class MetricsLog:
    """Appends rows with fixed columns to `<stem>.csv` and `<stem>.jsonl` (a resumed run keeps appending)."""

    def __init__(self, folder: str | Path, stem: str, columns: list[str]):
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.columns = list(columns)
        self.csv_path = folder / f"{stem}.csv"
        self.json_path = folder / f"{stem}.jsonl"
        if not self.csv_path.is_file():
            with self.csv_path.open("w", newline="", encoding="utf-8") as f:
                csv.writer(f).writerow(self.columns)

    def write(self, row: dict) -> None:
        """Append one row; missing columns are left empty, extra keys go only to the JSON line."""
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}
        with self.csv_path.open("a", newline="", encoding="utf-8") as f:
            csv.writer(f).writerow(["" if clean.get(c) is None else _fmt(clean[c]) for c in self.columns])
        with self.json_path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(clean, sort_keys=True) + "\n")


def _fmt(v) -> str:
    """Floats with 6 significant digits, everything else as str."""
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def summary(prefix: str, row: dict, keys: list[str]) -> str:
    """`prefix k1=v1 k2=v2` for the keys present (the console line of an event)."""
    parts = [f"{k}={_fmt(row[k])}" for k in keys if row.get(k) is not None]
    return " ".join([prefix, *parts])
