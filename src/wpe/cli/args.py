"""Argument types shared by the command modules."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

_NAMES = {int: "integers", float: "numbers", str: "names"}


def comma_list(cast: Callable[[str], Any] = str) -> Callable[[str], tuple]:
    """An argparse type for "a,b,c": a tuple of ``cast`` values, blanks dropped."""

    def parse(text: str) -> tuple:
        try:
            return tuple(cast(x.strip()) for x in text.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {_NAMES.get(cast, 'values')}, "
                                             f"got '{text}'") from None

    return parse
