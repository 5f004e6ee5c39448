"""Action sweeps (the paper's Section 5.2): does the world model move the arm the way each action says?

From a Meta-World start frame (the simulator's, seeded), each action dimension is driven at
+amplitude and at -amplitude (the others 0; for the gripper: close and open) for F world-model
frames, in the world model (`WorldModelEnv`, started from that frame) and in the simulator.

Direction-following is decided on the frames: a (dim, sign) sweep *follows* when its final
generated frame is closer to the true final frame of the same sweep than to the true final
frame of the opposite sweep. Distance: MSE over the pixels that are arm in either of those two
true frames (the simulator's masks), so both distances cover the same pixels; whole-frame MSE
where neither shows the arm. ``separation`` is the distance between the two true frames: near
0, the sweep cannot tell the directions apart (e.g. the arm is at a limit).

No arm displacement is reported. Generated frames have no mask, so it would have to come from
the pixels that change from the start frame, and on the simulator's own frames their centroid
does not track the sweep: it sits within a few pixels of the same point for every sweep,
gripper sweeps (where the arm barely moves) included. The robot mask covers the whole Sawyer
arm (about a quarter of a 64 px frame); its centroid does shift with the direction, but only
2-4 px over a full-amplitude 8-frame sweep.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from wpe.data.episode import MASK_ROBOT
from wpe.errors import WpeError
from wpe.io import atomic_path
from wpe.model.run import WorldModel
from wpe.rollout.config import SamplerConfig
from wpe.rollout.env import WorldModelEnv
from wpe.sim.metaworld import MetaWorldSim
from wpe.sim.vector import MetaWorldVectorEnv
from wpe.studies.common import jsonable

SIGNS = (1, -1)
DISTANCE = "arm-masked MSE over the union of the two true final frames' arm masks (whole-frame MSE where empty)"
DISPLACEMENT = (
    "not reported: the centroid of changed pixels does not track the sweep direction even on the "
    "simulator's frames (see wpe.studies.sweep)"
)


class SweepError(WpeError):
    """The sweep study cannot run on this world model."""


@dataclass(frozen=True)
class SweepConfig:
    task: str = "reach-v3"
    seeds: tuple[int, ...] = (0, 1)
    amplitude: float = 1.0
    frames: int = 8  # world-model frames per sweep
    sampler: SamplerConfig = SamplerConfig()

    def __post_init__(self) -> None:
        if not self.seeds or self.frames < 1 or not self.amplitude > 0:
            raise SweepError(
                f"need at least one seed, frames >= 1 and amplitude > 0, got seeds {list(self.seeds)}, "
                f"frames {self.frames}, amplitude {self.amplitude}"
            )


def _label(name: str, sign: int) -> str:
    if name == "gripper":  # Meta-World: +1 closes the fingers
        return "gripper close" if sign > 0 else "gripper open"
    return f"{name}{'+' if sign > 0 else '-'}"


def _chunk(dim: int, sign: int, cfg: SweepConfig, steps: int) -> np.ndarray:
    a = np.zeros((steps, MetaWorldSim.action_dim), np.float32)
    a[:, dim] = sign * cfg.amplitude
    return a


def true_sweeps(wm: WorldModel, cfg: SweepConfig) -> tuple[np.ndarray, np.ndarray]:
    """Simulator frames (S, D, 2, F + 1, H, W, 3) and masks (S, D, 2, F + 1, H, W) per seed, dim and sign."""
    k, n = wm.frame_skip, len(cfg.seeds)
    sim = MetaWorldVectorEnv.from_world_model(wm, n, cfg.task, masks=True, max_steps=cfg.frames * k)
    frames, masks = [], []
    try:
        for dim in range(MetaWorldSim.action_dim):
            for sign in SIGNS:
                sim.reset(seed=list(cfg.seeds))
                chunk = np.broadcast_to(_chunk(dim, sign, cfg, k), (n, k, MetaWorldSim.action_dim))
                for _ in range(cfg.frames):
                    sim.step(chunk)
                frames.append(np.stack([sim.video(i) for i in range(n)]))
                masks.append(np.stack([sim.masks(i) for i in range(n)]))
    finally:
        sim.close()

    def per_seed(xs: list[np.ndarray]) -> np.ndarray:  # (D * 2, S, ...) in (dim, sign) order -> (S, D, 2, ...)
        x = np.stack(xs)
        return np.moveaxis(x.reshape(MetaWorldSim.action_dim, len(SIGNS), *x.shape[1:]), 2, 0)

    return per_seed(frames), per_seed(masks)


def generated_sweeps(wm: WorldModel, start: np.ndarray, cfg: SweepConfig) -> tuple[np.ndarray, np.ndarray]:
    """World-model frames (S, D, 2, F + 1, H, W, 3) from the start frames (S, H, W, 3), all sweeps in one
    batch, and the action values clipped to the training data's range (S, D, 2)."""
    k, d = wm.frame_skip, MetaWorldSim.action_dim
    rows = [(s, dim, sign) for s in range(len(cfg.seeds)) for dim in range(d) for sign in SIGNS]
    env = WorldModelEnv(wm, len(rows), max_steps=cfg.frames * k, sampler=cfg.sampler)
    try:
        env.reset(seed=list(range(len(rows))), options={"frames": start[[s for s, _, _ in rows]]})
        chunk = np.stack([_chunk(dim, sign, cfg, k) for _, dim, sign in rows])
        for _ in range(cfg.frames):
            *_, info = env.step(chunk)
        videos = np.stack([env.video(i) for i in range(len(rows))])
    finally:
        env.close()
    return (videos.reshape(len(cfg.seeds), d, len(SIGNS), *videos.shape[1:]),
            info["clipped_total"].reshape(len(cfg.seeds), d, len(SIGNS)))  # fmt: skip


def _mse(a: np.ndarray, b: np.ndarray, region: np.ndarray) -> float:
    err = ((a.astype(np.float32) - b) / 255) ** 2
    return float(err.mean(-1)[region].mean() if region.any() else err.mean())


def sweep(wm: WorldModel, cfg: SweepConfig) -> tuple[dict, np.ndarray, np.ndarray]:
    """Run every sweep in the simulator and the world model. Returns the result (per (dim, sign):
    distances and decision, per seed and averaged over seeds) and the true and generated
    frames (S, D, 2, F + 1, H, W, 3)."""
    if wm.action_dim != MetaWorldSim.action_dim:
        raise SweepError(
            f"the sweep study drives Meta-World's {MetaWorldSim.action_dim} action dims; this run was "
            f"trained on {wm.action_dim}-dim actions (config.json: data.action_dim)"
        )
    true, masks = true_sweeps(wm, cfg)
    gen, clipped = generated_sweeps(wm, true[:, 0, 0, 0], cfg)
    names = MetaWorldSim.action_names
    sweeps = []
    for dim in range(MetaWorldSim.action_dim):
        for j, sign in enumerate(SIGNS):
            per_seed = []
            for s, seed in enumerate(cfg.seeds):
                same, opp = true[s, dim, j, -1], true[s, dim, 1 - j, -1]
                region = (masks[s, dim, j, -1] == MASK_ROBOT) | (masks[s, dim, 1 - j, -1] == MASK_ROBOT)
                d_same, d_opp = _mse(gen[s, dim, j, -1], same, region), _mse(gen[s, dim, j, -1], opp, region)
                per_seed.append({
                    "seed": seed, "same": d_same, "opposite": d_opp, "separation": _mse(same, opp, region),
                    "arm_pixels": int(region.sum()), "follows": bool(d_same < d_opp),
                    "clipped_world_model": int(clipped[s, dim, j]),
                })  # fmt: skip
            mean = {k: float(np.mean([p[k] for p in per_seed])) for k in ("same", "opposite", "separation")}
            sweeps.append(
                {
                    "dim": dim,
                    "name": names[dim],
                    "sign": sign,
                    "label": _label(names[dim], sign),
                    **mean,
                    "follows": mean["same"] < mean["opposite"],
                    "follows_fraction": float(np.mean([p["follows"] for p in per_seed])),
                    "per_seed": per_seed,
                }
            )
    result = {
        "config": asdict(cfg),
        "distance": DISTANCE,
        "displacement": DISPLACEMENT,
        "followed": sum(x["follows"] for x in sweeps),
        "sweeps": sweeps,
    }
    return jsonable(result), true, gen


def format_table(result: dict) -> str:
    lines = [
        f"distance: {result['distance']}",
        "",
        "| sweep | to same true | to opposite true | true separation | follows (seeds) |",
        "|---|---|---|---|---|",
    ]
    for x in result["sweeps"]:
        lines.append(
            f"| {x['label']} | {x['same']:.4g} | {x['opposite']:.4g} | {x['separation']:.4g} | "
            f"{'yes' if x['follows'] else 'no'} ({x['follows_fraction']:.0%}) |"
        )
    lines.append(f"{result['followed']} of {len(result['sweeps'])} sweeps follow their direction")
    return "\n".join(lines) + "\n"


def contact_sheet(result: dict, true: np.ndarray, gen: np.ndarray, path: str | Path, seed_index: int = 0) -> None:
    """PNG: for each sweep of one seed, a row of true frames and a row of generated frames over time."""
    from matplotlib.figure import Figure  # no pyplot: no global state, no display needed

    rows, labels = [], []
    for x in result["sweeps"]:
        j = SIGNS.index(x["sign"])
        for name, video in (("true", true), ("generated", gen)):
            rows.append(np.concatenate(list(video[seed_index, x["dim"], j]), axis=1))
            labels.append(f"{x['label']} {name}")
    sheet = np.concatenate(rows, axis=0)
    h, w = true.shape[-3:-1]
    fig = Figure(figsize=(sheet.shape[1] / 80 + 1.6, sheet.shape[0] / 80 + 0.6), dpi=100)
    ax = fig.add_subplot()
    ax.imshow(sheet)
    ax.set(
        yticks=np.arange(len(rows)) * h + h / 2,
        xticks=np.arange(true.shape[3]) * w + w / 2,
        xticklabels=range(true.shape[3]),
        xlabel="world-model frame",
        title=f"{result['config']['task']}, seed {result['config']['seeds'][seed_index]}",
    )
    ax.set_yticklabels(labels, fontsize=7)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
