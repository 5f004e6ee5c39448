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


def add_action_guidance(parser: argparse.ArgumentParser | argparse._ArgumentGroup, default: float = 1.0) -> None:
    """``--action-guidance W``, the same flag wherever world-model frames are sampled."""
    parser.add_argument("--action-guidance", type=float, default=default, metavar="W",
                        help="classifier-free guidance on the actions, w > 1 follows them more (needs a model "
                             "trained with --action-dropout; 2 network passes per step)")
