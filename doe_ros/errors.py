"""The one exception type for mistakes a user can make (bad path, bad bag, bad checkpoint, bad value).

`doe-ros` prints its message as one line and exits 1, without a traceback. Code in every layer raises it
(or ValueError for programming-level misuse of an API); nothing else catches it. `check_known` and
`from_known` are the one check of a config dict's keys against its dataclass, shared by every layer;
`run_reporting` is the one place that turns a UserError into that line and exit code.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import fields
from typing import Any


class UserError(Exception):
    """A problem the user can fix; the message names the thing and what was expected."""


def check_known(cls, d: dict[str, Any], what: str, prefix: str = "") -> None:
    """UserError naming `what` and the keys of `d` that are no field of dataclass `cls` (shown as `prefix`+key)."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise UserError(f"{what}: unknown key(s) {[prefix + k for k in unknown]}; "
                        f"expected a subset of {sorted(known)}")


def from_known(cls, d: dict[str, Any], what: str):
    """Build a flat dataclass from a dict; unknown keys are a UserError naming `what`."""
    check_known(cls, d, what)
    return cls(**d)


def run_reporting(program: str, run: Callable[[], int | None]) -> int:
    """Exit code of `run()`: a UserError becomes one line `PROGRAM: error: ...` and 1, Ctrl-C 130."""
    try:
        return int(run() or 0)
    except UserError as err:
        print(f"{program}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
