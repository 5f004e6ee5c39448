import os

# Headless MuJoCo rendering: mujoco picks its GL backend when first imported, so this must
# run before any test module imports it.
os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

TINY = {"dim": 32, "depth": 1, "num_heads": 2, "patch_size": 4}


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny tensors: OpenMP synchronisation across threads costs more than it saves."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def grid_run(tmp_path_factory) -> Path:
    """A real (tiny) trained world-model run, shared by the rollout and evaluation tests: gridworld at
    32 px (2-dim actions; dataset at RUN/../grid), identity codec, frame skip 2, window of 6 frames, 2 steps."""
    from wpe.collect import CollectConfig, collect
    from wpe.model.codecs import IdentityCodec
    from wpe.training.config import TrainConfig
    from wpe.training.world_model import train

    root = tmp_path_factory.mktemp("rollout")
    data, codec, run = root / "grid", root / "codec", root / "run"
    collect(CollectConfig(env="gridworld", tasks=("grid",), noise=(0.0, 0.5), episodes=3, max_steps=16,
                          resolution=32, workers=1, test_fraction=0.34), data, progress=False)
    IdentityCodec().save(codec)
    cfg = TrainConfig(steps=2, batch_size=2, clip_length=6, frame_skip=2, precision="fp32", model_overrides=TINY,
                      val_every=1000, ckpt_every=2, log_every=1, val_episodes=0)
    train(data, codec, run, cfg, cache_dir=None, progress=False)
    return run
