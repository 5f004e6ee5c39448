import os

# Headless MuJoCo rendering: mujoco picks its GL backend when first imported, so this must
# run before any test module imports it.
os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny tensors: OpenMP synchronisation across threads costs more than it saves."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def four_gpus(monkeypatch):
    """A machine that reports 4 GPUs (nothing may run on them: this torch has no CUDA)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    flags = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    yield
    # resolve_device enables TF32 for CUDA (flags monkeypatch cannot undo: torch's getattr hooks)
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = flags


@pytest.fixture(scope="session")
def grid_run(tmp_path_factory) -> Path:
    """A real (tiny) trained world-model run, shared by the rollout and evaluation tests: gridworld at
    32 px (2-dim actions; dataset at RUN/../grid), identity codec, frame skip 2, window of 6 frames, 2 steps."""
    from tiny_runs import train_tiny
    from wpe.collect import CollectConfig, collect

    root = tmp_path_factory.mktemp("rollout")
    data = root / "grid"
    collect(
        CollectConfig(
            env="gridworld",
            tasks=("grid",),
            noise=(0.0, 0.5),
            episodes=3,
            max_steps=16,
            resolution=32,
            workers=1,
            test_fraction=0.34,
        ),
        data,
        progress=False,
    )
    return train_tiny(data, root, clip_length=6, frame_skip=2)
