"""Helpers every study shares: NaN-aware means and ratios, strict JSON, and the report files."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from wpe.io import write_bytes, write_json


def nanmean(v: np.ndarray, axis: int | None = None) -> np.ndarray:
    """Mean over the defined values; NaN, without a warning, where none is (no arm in view)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(v, axis=axis)


def ratio(a: float, b: float) -> float:
    return a / b if b > 0 else float("nan")


def jsonable(obj: Any) -> Any:
    """``obj`` with NaN/inf floats replaced by None (strict JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    return obj


def write_study(out: str | Path, name: str, result: dict, table: str, plot: Callable[[dict, Path], None]) -> list[Path]:
    """A study's report files: OUT/NAME.json (``result``), NAME.md (``table``) and NAME.png (``plot``)."""
    paths = [Path(out) / f"{name}.{ext}" for ext in ("json", "md", "png")]
    write_json(paths[0], result)
    write_bytes(paths[1], table.encode())
    plot(result, paths[2])
    return paths
