"""What swapping actions does in the real simulator: the yardstick for `fidelity`'s action sensitivity.

`fidelity` rolls each held-out episode out under a same-task partner's actions and divides the
moving-region MSE (against the episode's true frames) by the MSE under its own actions. How
large that ratio can get depends on how different the partner's actions make the future in
reality, which the world model's data cannot show. Here the same swaps are replayed in
Meta-World from each episode's seed: its own recorded actions up to the last context frame,
then the partner's, rendered with the world model's camera and frame skip. That gives

- the swap's true effect: the moving-region MSE (the pixels `fidelity` scores) of the
  simulator's swapped frames against its replay of the episode's own actions;
- the sensitivity of a perfect model: those frames through the run's codec against the codec's
  own reconstruction error (the codec is every rollout's floor);
- the sensitivity a model with the measured error E would have if it followed the swap as
  reality does, assuming its error adds to the swap's effect: 1 + effect / E.

A replay check guards the premise: the simulator's state at the last context frame, reached
with the episode's own actions, must be the recorded one (same seed, same trajectory; the
frames differ slightly, the recordings being lossy video).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence

import numpy as np

from wpe.data.episode import Episode
from wpe.errors import WpeError
from wpe.evaluation.fidelity import FidelityConfig, FidelityReport, frame_metrics, jsonable, reconstruct
from wpe.sim.vector import MetaWorldVectorEnv
from wpe.training.checkpoint import WorldModel

REPLAY_TOLERANCE = 1e-5  # max |state difference|: the replay must be the recording's trajectory


class SwapReferenceError(WpeError, ValueError):
    """The swaps cannot be replayed in the simulator."""


def _steps(cfg: FidelityConfig, frame_skip: int) -> tuple[int, int]:
    """Raw steps: where the partner's actions take over (the last context frame), and the end."""
    switch = (cfg.start + cfg.context - 1) * frame_skip
    return switch, switch + cfg.frames * frame_skip


def swapped_actions(own: Episode, partner: Episode, cfg: FidelityConfig, frame_skip: int) -> np.ndarray:
    """Raw actions (end, A) of a swap: ``own``'s up to the last context frame, then ``partner``'s,
    the per-step form of the frame actions `fidelity` gives the model."""
    switch, end = _steps(cfg, frame_skip)
    return np.concatenate([own.actions[:switch], partner.actions[switch:end]])


def simulated_swaps(wm: WorldModel, episodes: Sequence[Episode], pairs: Sequence[tuple[int, int]],
                    cfg: FidelityConfig) -> dict[str, np.ndarray]:
    """Each pair (i, j) replayed in the simulator from episode i's seed, at world-model frame rate:
    "own" frames (P, c + n, H, W, 3) under episode i's actions throughout, "swapped"
    frames (P, n, ...) under partner j's actions after the context, and "state_error" (P,): the
    largest state difference from the recording at the last context frame."""
    k, c, n, s = wm.frame_skip, cfg.context, cfg.frames, cfg.start
    switch, end = _steps(cfg, k)
    h, w = episodes[0].frames.shape[1:3]
    out = {"own": np.zeros((len(pairs), c + n, h, w, 3), np.uint8),
           "swapped": np.zeros((len(pairs), n, h, w, 3), np.uint8), "state_error": np.zeros(len(pairs))}
    check_replayable([episodes[i] for i, _ in pairs])
    by_task: dict[str, list[int]] = defaultdict(list)
    for row, (i, _) in enumerate(pairs):
        by_task[episodes[i].task].append(row)
    for task, rows in by_task.items():
        env = MetaWorldVectorEnv.from_world_model(wm, 2 * len(rows), task, max_steps=end)
        try:  # envs 2r: episode i's own actions; 2r + 1: the partner's after the context
            _, info = env.reset(seed=[int(episodes[pairs[r][0]].seed) for r in rows for _ in range(2)])
            raw = np.stack([a for r in rows for a in (episodes[pairs[r][0]].actions[:end],
                                                       swapped_actions(episodes[pairs[r][0]], episodes[pairs[r][1]], cfg, k))])
            recorded = np.stack([episodes[pairs[r][0]].states[switch] for r in rows])
            for f in range(end // k + 1):  # f = 0: the reset
                if f:
                    *_, info = env.step(raw[:, (f - 1) * k : f * k])
                if f * k == switch:
                    out["state_error"][rows] = np.abs(info["state"][0::2] - recorded).max(axis=-1)
            for env_row, r in enumerate(rows):
                own_video = env.video(2 * env_row)
                out["own"][r] = own_video[s : s + c + n]
                out["swapped"][r] = env.video(2 * env_row + 1)[s + c : s + c + n]
        finally:
            env.close()
    return out


def check_replayable(episodes: Sequence[Episode]) -> None:
    """Refuse, before any work, episodes the simulator cannot replay."""
    for ep in episodes:
        if not (ep.source or "").startswith("metaworld"):
            raise SwapReferenceError(f"episode {ep.episode_id} was not collected in Meta-World (source "
                                     f"{ep.source!r}): only Meta-World episodes can be replayed")
        if ep.seed is None or ep.states is None:
            raise SwapReferenceError(f"episode {ep.episode_id} has no seed or states: it cannot be replayed")


def _report_pairs(episodes: Sequence[Episode], report: FidelityReport) -> tuple[list[Episode], list[tuple[int, int]]]:
    """``report``'s episodes in its order (from ``episodes``, those `fidelity` scored) and its swap pairs."""
    by_id = {e.episode_id: e for e in episodes}
    pairs = list(zip(report.paired, report.partners))
    if not pairs:
        raise SwapReferenceError("no swapped pairs in the report (fidelity ran without swaps, or no task has two episodes)")
    return [by_id[eid] for eid in report.episodes], pairs


def simulate_report(wm: WorldModel, episodes: Sequence[Episode], report: FidelityReport) -> dict[str, np.ndarray]:
    """`simulated_swaps` of ``report``'s pairs."""
    eps, pairs = _report_pairs(episodes, report)
    return simulated_swaps(wm, eps, pairs, report.config)


def swap_reference(wm: WorldModel, episodes: Sequence[Episode], report: FidelityReport,
                   simulated: dict[str, np.ndarray] | None = None) -> dict:
    """The simulator's view of ``report``'s swaps (``episodes``: those `fidelity` scored).
    ``simulated``: `simulate_report` of a report with the same pairs (it does not depend on the
    model: pass it to score several models or guidance scales on one replay)."""
    cfg = report.config
    eps, pairs = _report_pairs(episodes, report)
    sim = simulated_swaps(wm, eps, pairs, cfg) if simulated is None else simulated
    if sim["state_error"].max() > REPLAY_TOLERANCE:
        worst = int(sim["state_error"].argmax())
        raise SwapReferenceError(f"the simulator does not reproduce episode {eps[pairs[worst][0]].episode_id} from its "
                                 f"seed (state differs by {sim['state_error'].max():.2e} at the last context frame): "
                                 "another task setup or simulator version than the recording's?")
    c, k, rows = cfg.context, wm.frame_skip, [i for i, _ in pairs]
    own = sim["own"][:, c:]

    def moving(pred: np.ndarray, true: np.ndarray, last: np.ndarray, masks: np.ndarray | None) -> np.ndarray:
        """Moving-region MSE (P, n), as `fidelity` computes it."""
        return frame_metrics(pred, true, last, masks, cfg.moving_threshold)["moving_mse"]

    # Scored as `fidelity` scores the model: against the recorded frames, in their moving region.
    recorded = report.true[rows]
    rec_last = np.stack([eps[i].frames[(cfg.start + c - 1) * k] for i in rows])
    idx = (cfg.start + c + np.arange(cfg.frames)) * k
    rec_masks = None if any(eps[i].masks is None for i in rows) else np.stack([eps[i].masks[idx] for i in rows])
    perfect = float(np.nanmean(moving(reconstruct(wm, own), recorded, rec_last, rec_masks)))
    perfect_swapped = float(np.nanmean(moving(reconstruct(wm, sim["swapped"]), recorded, rec_last, rec_masks)))
    # The swap itself, render against render (the recordings are lossy video).
    effect_per_frame = moving(sim["swapped"], own, sim["own"][:, c - 1], rec_masks)
    effect = float(np.nanmean(effect_per_frame))
    model_error = float(np.nanmean(report.model["moving_mse"][rows]))
    # Per generated frame: the swap's true effect beside how far the model's swapped rollouts
    # move from its own error (its response, if errors add).
    response = report.swapped["moving_mse"] - report.model["moving_mse"][rows]
    return {
        "pairs": len(pairs),
        "replay_state_error": float(sim["state_error"].max()),
        "recording_vs_render/mse": float((((own.astype(np.float32) - recorded) / 255) ** 2).mean()),
        "swap_effect/moving_mse": effect,
        "perfect_model/moving_mse": perfect,
        "perfect_model/swapped_moving_mse": perfect_swapped,
        "perfect_model/action_sensitivity": perfect_swapped / perfect if perfect > 0 else float("nan"),
        "model/moving_mse": model_error,
        "following_model/action_sensitivity": 1 + effect / model_error if model_error > 0 else float("nan"),
        "per_frame": jsonable({"swap_effect": np.nanmean(effect_per_frame, axis=0).tolist(),
                               "model_response": np.nanmean(response, axis=0).tolist()}),
    }
