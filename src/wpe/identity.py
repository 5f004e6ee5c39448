"""One identity for a world-model run, a reward and a policy checkpoint, however a spec names them.

A spec names files: ``worldmodel:RUN``, ``classifier:PATH``, ``bc:PATH`` (under any wrappers) and
the ``root=`` of ``suite:NAME?root=DIR``. Typed relative, typed absolute, through a symlink or from
another directory, one file is one thing, so `canonical` rewrites each of those paths to its
resolved absolute form and leaves the rest of the spec (options, queries) as it is. Results keys
(`wpe.evaluation.store.EpisodeKey`) hold canonical specs, so ``wpe demo``'s store and a hand-run
``wpe evaluate --env worldmodel:artifacts/...`` pair their episodes.

A store writes a path relative to its own directory where the two lie in one checkout or home
(`relative_to`), so a checkout moved with its runs still resumes them, and reads it back through
`absolute_from`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

_WRAPPER = re.compile(r"^((?:noise|chunk|bridge)\([^()]*\):)(.+)$", re.S)
_PATH_SCHEMES = ("worldmodel", "classifier", "bc")
_SUITE_ROOT = re.compile(r"([?&]root=)([^&]*)")


def map_paths(spec: str, fn: Callable[[str], str]) -> str:
    """``spec`` with each file path it names replaced by ``fn(path)``; other specs unchanged."""
    if m := _WRAPPER.match(spec):
        return m.group(1) + map_paths(m.group(2), fn)
    scheme, colon, rest = spec.partition(":")
    if colon and scheme in _PATH_SCHEMES and rest:
        path, q, query = rest.partition("?")
        return f"{scheme}:{fn(path) if path else path}{q}{query}"
    if colon and scheme == "suite":
        return f"{scheme}:{_SUITE_ROOT.sub(lambda r: r.group(1) + fn(r.group(2)), rest)}"
    return spec


def canonical(spec: str) -> str:
    """``spec`` (stripped) with every file path it names resolved to its absolute form."""
    return _canonical(spec.strip(), os.getcwd())


@lru_cache(maxsize=4096)
def _canonical(spec: str, cwd: str) -> str:  # cwd: a relative path means another file elsewhere
    return map_paths(spec, lambda p: str((Path(cwd) / Path(p).expanduser()).resolve()))


SHARED_DEPTH = 2  # directories below the filesystem's root that a path and a store must share to be written relative


def relative_to(spec: str, root: Path) -> str:
    """A canonical ``spec`` as a store in directory ``root`` writes it: each path relative to
    ``root`` where the two share at least ``SHARED_DEPTH`` directories (a checkout, a home), else
    absolute: ``/scratch/shared/wm`` seen from ``/scratch/alice/wpe/runs`` stays absolute, so moving
    the checkout elsewhere does not move it."""
    base = root.resolve()

    def rel(p: str) -> str:
        if len(Path(os.path.commonpath([base, p])).parts) <= SHARED_DEPTH:
            return p
        return os.path.relpath(p, base)

    return map_paths(spec, rel)


def absolute_from(spec: str, root: Path) -> str:
    """The canonical form of a ``spec`` that a store in directory ``root`` wrote (`relative_to`):
    its relative paths were made from resolved ones, so joining them back needs no resolving."""
    base = root.resolve()
    return map_paths(spec, lambda p: p if os.path.isabs(p) else os.path.normpath(base / p))


def location_free(spec: str) -> str:
    """``spec`` with each path cut to its last component: the same on every machine that names
    the same files, wherever its checkout lies (what a shard split hashes)."""
    return map_paths(spec, lambda p: Path(p).name)
