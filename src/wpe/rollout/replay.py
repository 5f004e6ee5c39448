"""World-model replays of recorded episodes, written as a labelled dataset.

Each episode's first frame and its recorded actions go through `WorldModelEnv` (the same
blockwise sampler policies meet), and the generated video is stored with the episode's
true success label. Judging these videos with a reward model gives the paper's "WPE
accuracy" column (Table 1): does the reward still read success correctly when the frames
come from the world model? Frames are at world-model rate; each frame's action is the k raw
actions it spans, concatenated (action_dim = k * A), so the dataset is self-consistent.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from wpe.data import open_dataset
from wpe.data.dataset import DatasetInfo
from wpe.data.episode import Episode
from wpe.data.native import NativeWriter
from wpe.errors import DatasetError
from wpe.model.run import load_world_model
from wpe.rollout.config import SamplerConfig
from wpe.rollout.env import WorldModelEnv
from wpe.torch_utils import resolve_device


def replay_dataset(
    run: str | Path,
    data: str | Path,
    out: str | Path,
    split: str = "test",
    episodes_per_task: int | None = None,
    batch_size: int = 8,
    sampler: SamplerConfig = SamplerConfig(),
    progress: bool = True,
    device: str = "auto",
) -> int:
    """Replay the labelled ``split`` episodes of ``data`` in the world model ``run`` on ``device``
    (`wpe.torch_utils.resolve_device`) into the native dataset ``out`` (resumable: replayed
    episodes are kept). Returns episodes written now."""
    on = resolve_device(device)
    wm = load_world_model(run, on)
    ds = open_dataset(data)
    k = wm.frame_skip
    recs = [r for r in ds.records() if r.split == split and r.success is not None]
    if episodes_per_task:
        kept, count = [], {}
        for r in recs:
            if count.get(r.task, 0) < episodes_per_task:
                kept.append(r)
                count[r.task] = count.get(r.task, 0) + 1
        recs = kept
    if not recs:
        raise DatasetError(ds.path, f"no labelled episodes in split {split!r} (splits: {sorted(ds.splits())})", "split")
    info = DatasetInfo(
        fps=ds.info.fps / k,
        height=ds.info.height,
        width=ds.info.width,
        action_dim=k * ds.info.action_dim,
        camera=ds.info.camera,
        source=f"world model {run}",
        render=dict(ds.info.render),
    )
    # The dataset's provenance must match to resume: the settings every replay has recorded, and the
    # others where they differ from their defaults, so outputs started before those existed resume;
    # so too the device where it is not the CPU, which every earlier replay ran on (CUDA samples
    # other noise and rounds differently).
    settings, defaults = asdict(sampler.with_steps(wm.config.sampling_steps)), asdict(SamplerConfig())
    recorded = {k: v for k, v in settings.items() if k in ("ddim_steps", "precision") or v != defaults[k]}
    if on.type != "cpu":
        recorded["device"] = on.type
    provenance = {"writer": "wpe replay", "run": str(Path(run).resolve()), "data": str(ds.path), "split": split}
    writer = NativeWriter(out, info, {**provenance, **recorded})
    todo = [r for r in recs if not writer.has(r.episode_id)]
    for start in tqdm(range(0, len(todo), batch_size), desc="replay", unit="batch", disable=not progress):
        batch = todo[start : start + batch_size]
        episodes = [ds.load(r.episode_id) for r in batch]
        steps = min(len(e) - 1 for e in episodes) // k * k
        if steps < k:
            raise DatasetError(
                ds.path,
                f"episodes of {min(len(e) for e in episodes)} frames are shorter than one "
                f"world-model frame ({k} steps)",
                "frames",
            )
        env = WorldModelEnv(wm, len(batch), max_steps=steps, sampler=sampler, dataset=ds)
        env.reset(seed=list(range(len(batch))), options={"episodes": [r.episode_id for r in batch]})
        for t in range(0, steps, k):
            env.step(np.stack([e.actions[t : t + k] for e in episodes]))
        for i, (rec, ep) in enumerate(zip(batch, episodes)):
            video = env.video(i)
            # The last frame's k actions run past the replayed steps: pad with the last recorded one.
            raw = ep.actions[: len(video) * k]
            raw = np.concatenate([raw, np.repeat(raw[-1:], len(video) * k - len(raw), 0)])
            actions = raw.reshape(len(video), k * ep.action_dim)
            writer.add(
                rec.episode_id,
                Episode(
                    frames=video,
                    actions=actions,
                    instruction=ep.instruction,
                    success=rec.success,
                    task=ep.task,
                    source=f"world model {run}",
                    seed=ep.seed,
                ),
            )
    writer.finalize()
    return len(todo)
