"""Argument types shared by the command modules."""

from __future__ import annotations

import argparse
import dataclasses
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from wpe.errors import WpeError
from wpe.processes import MAX_AUTO_WORKERS
from wpe.rollout.config import SamplerConfig
from wpe.torch_utils import DEVICE_HELP

_NAMES = {int: "integers", float: "numbers", str: "names"}
T = TypeVar("T")


def comma_list(cast: Callable[[str], Any] = str) -> Callable[[str], tuple]:
    """An argparse type for "a,b,c": a tuple of ``cast`` values, blanks dropped."""

    def parse(text: str) -> tuple:
        try:
            return tuple(cast(x.strip()) for x in text.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated {_NAMES.get(cast, 'values')}, got '{text}'"
            ) from None

    return parse


def add_device_arg(parser: argparse.ArgumentParser | argparse._ArgumentGroup, default: str = "auto") -> None:
    """``--device``, the one device rule of every command (`wpe.torch_utils.resolve_device`)."""
    parser.add_argument("--device", default=default, help=f"{DEVICE_HELP} (default {default})")


def add_workers_arg(parser: argparse.ArgumentParser | argparse._ArgumentGroup, default: str = "1") -> None:
    """``--workers N|auto`` (`wpe.processes.resolve_workers` reads it back; auto is None)."""

    def parse(text: str) -> int | None:
        if text == "auto":
            return None
        if text.isdigit() and int(text) >= 1:
            return int(text)
        raise argparse.ArgumentTypeError(f"expected a count >= 1 or 'auto', got '{text}'")

    parser.add_argument(
        "--workers",
        type=parse,
        default=parse(default),
        help="processes that split the episodes, each with an equal share of the CPU threads; auto: on a "
        f"CPU one per thread of torch's pool, up to {MAX_AUTO_WORKERS}, on a GPU one (default {default})",
    )


def add_render_args(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup, camera: str, fovy: float, goal_marker: float | None
) -> None:
    """``--camera``, ``--fovy`` and ``--goal-marker``: how Meta-World frames look (`MetaWorldConfig`)."""
    parser.add_argument("--camera", default=camera, help=f"Meta-World camera (default {camera})")
    parser.add_argument(
        "--fovy", type=float, default=fovy, help=f"vertical field of view, degrees; smaller zooms in (default {fovy:g})"
    )
    parser.add_argument(
        "--goal-marker",
        type=float,
        default=goal_marker,
        metavar="RADIUS",
        help="draw the task's goal as a translucent blue sphere of this radius in m, e.g. 0.05, reach's success "
        "distance (tasks without a goal site render as usual; default: Meta-World's own marker)",
    )


SAMPLER = "sampler."  # argparse dest prefix of the SamplerConfig flags


def add_sampler_args(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    base: SamplerConfig = SamplerConfig(),
    exclude: Sequence[str] = (),
) -> None:
    """A flag per `SamplerConfig` field (``--ddim-steps``, ``--rolling-cache/--no-rolling-cache``,
    ...), defaults from ``base``, help from the field's metadata; `sampler_config` reads them back.
    ``exclude``: fields the command sets itself (e.g. a study that sweeps the context)."""
    hints = typing.get_type_hints(SamplerConfig)
    for f in dataclasses.fields(SamplerConfig):
        if f.name in exclude:
            continue
        default, meta = getattr(base, f.name), f.metadata
        kind = hints[f.name]
        extra: dict[str, Any] = (
            {"action": argparse.BooleanOptionalAction}
            if kind is bool
            else {
                "type": next(t for t in (int, float, str) if t is kind or t in typing.get_args(kind)),
                "metavar": meta.get("metavar", "N"),
            }
        )
        if "choices" in meta:
            extra.update(choices=meta["choices"], metavar=None)
        shown = meta["none"] if default is None else default
        parser.add_argument(
            "--" + f.name.replace("_", "-"),
            dest=SAMPLER + f.name,
            default=default,
            help=f"{meta['help']} (default {shown})",
            **extra,
        )


def sampler_config(args: argparse.Namespace, base: SamplerConfig = SamplerConfig()) -> SamplerConfig:
    """``base`` with the settings of the `add_sampler_args` flags parsed into ``args``."""
    given = {k[len(SAMPLER) :]: v for k, v in vars(args).items() if k.startswith(SAMPLER)}
    try:
        return dataclasses.replace(base, **given)
    except ValueError as exc:  # e.g. --rolling-cache with --no-use-cache
        raise WpeError(f"sampler settings: {exc}") from None


def config_from_args(cls: type[T], args: argparse.Namespace, **given: Any) -> T:
    """A ``cls`` dataclass from the parsed flags of the same names (``--batch-size`` for
    ``batch_size``), plus ``given``; fields without a flag keep their defaults."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    flags = {k: v for k, v in vars(args).items() if k in names and k not in given}
    return cls(**flags, **given)


def write_table_and_json(out: str | Path, name: str, table: str, data: dict) -> None:
    """``out/NAME.md`` (the printed table) and ``out/NAME.json`` (its data), then say so."""
    from wpe.io import write_bytes, write_json

    out = Path(out)
    write_bytes(out / f"{name}.md", table.encode())
    write_json(out / f"{name}.json", data)
    print(f"wrote {out / f'{name}.md'}, {out / f'{name}.json'}")
