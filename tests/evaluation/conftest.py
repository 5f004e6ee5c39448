"""Shared fixtures of the evaluation tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from tiny_runs import TINY, train_tiny
from wpe.collect import CollectConfig, collect
from wpe.reward.classifier import ClassifierConfig, train_classifier


@pytest.fixture(scope="session")
def mw_run(tmp_path_factory) -> dict[str, Path]:
    """A Meta-World dataset (reach succeeds, push does not in 56 steps), a 2-step world model on it
    (identity codec, frame skip 4) and a 3-step success classifier."""
    root = tmp_path_factory.mktemp("evaluate")
    data, clf = root / "mw", root / "clf.safetensors"
    collect(
        CollectConfig(
            env="metaworld",
            tasks=("reach-v3", "push-v3"),
            episodes=3,
            max_steps=56,
            workers=1,
            test_fraction=0.34,
            masks=False,
        ),
        data,
        progress=False,
    )
    run = train_tiny(data, root, clip_length=6, frame_skip=4, model_overrides={**TINY, "patch_size": 8})
    train_classifier(data, clf, ClassifierConfig(steps=3, batch_size=4, frames=4, width=8, eval_every=1))
    return {"data": data, "run": run, "classifier": clf}
