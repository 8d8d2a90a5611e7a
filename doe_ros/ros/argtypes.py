"""argparse types shared by the bag and topic tools (play, record, echo)."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def float_type(what: str = "a number", zero_ok: bool = False) -> Callable[[str], float]:
    """An argparse type: a float > 0 (>= 0 with `zero_ok`); a non-number is reported as not `what`."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if zero_ok and value < 0:
            raise argparse.ArgumentTypeError(f"{text} is negative")
        if not zero_ok and value <= 0:
            raise argparse.ArgumentTypeError(f"{text} is not > 0")
        return value

    return parse
