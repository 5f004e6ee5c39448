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
  reality does, assuming its error adds to the swap's effect: 1 + effect / E;
- the same for error of the kind a briefly trained diffusion model makes, blur: the perfect
  model's frames, each blurred until its error is the model's at that frame, under the true
  and the swapped actions. A blurred arm moved elsewhere costs less than a sharp one, so the
  additive estimate is the optimistic one. Also the largest blur, and so error, at which such
  a model still reaches a target sensitivity;
- the model's divergence: how far its swapped rollouts move from its own (frame against frame,
  in the moving region), beside the simulator's (the swap's effect) and the blurred following
  model's. It separates "ignores the actions" from "follows them, blurred";
- which reality each rollout frame is nearer, the episode's or the swap's: the share of the
  model's swapped frames nearer the swap's reality (a model that ignores its actions stays
  near the episode's), beside the same for its own rollouts and the blurred following model.

A replay check guards the premise: the simulator's state at the last context frame, reached
with the episode's own actions, must be the recorded one (same seed, same trajectory; the
frames differ slightly, the recordings being lossy video).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence

import numpy as np
from scipy.ndimage import gaussian_filter

from wpe.data.episode import Episode
from wpe.errors import WpeError
from wpe.model.run import WorldModel
from wpe.sim.vector import MetaWorldVectorEnv
from wpe.studies.common import jsonable, nanmean, ratio
from wpe.studies.fidelity import FidelityConfig, FidelityReport, reconstruct
from wpe.studies.metrics import moving_region, region_mse

REPLAY_TOLERANCE = 1e-5  # max |state difference|: the replay must be the recording's trajectory
MAX_BLUR = 16.0  # largest Gaussian sigma (pixels) the blurred following model searches
BLUR_CURVE = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0)  # sigmas at which the blurred following model is tabled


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


def simulated_swaps(
    wm: WorldModel, episodes: Sequence[Episode], pairs: Sequence[tuple[int, int]], cfg: FidelityConfig
) -> dict[str, np.ndarray]:
    """Each pair (i, j) replayed in the simulator from episode i's seed, at world-model frame rate:
    "own" frames (P, c + n, H, W, 3) under episode i's actions throughout, "swapped"
    frames (P, n, ...) under partner j's actions after the context, and "state_error" (P,): the
    largest state difference from the recording at the last context frame."""
    k, c, n, s = wm.frame_skip, cfg.context, cfg.frames, cfg.start
    switch, end = _steps(cfg, k)
    h, w = episodes[0].frames.shape[1:3]
    out = {
        "own": np.zeros((len(pairs), c + n, h, w, 3), np.uint8),
        "swapped": np.zeros((len(pairs), n, h, w, 3), np.uint8),
        "state_error": np.zeros(len(pairs)),
    }
    check_replayable([episodes[i] for i, _ in pairs])
    by_task: dict[str, list[int]] = defaultdict(list)
    for row, (i, _) in enumerate(pairs):
        by_task[episodes[i].task].append(row)
    for task, rows in by_task.items():
        env = MetaWorldVectorEnv.from_world_model(wm, 2 * len(rows), task, max_steps=end)
        try:  # envs 2r: episode i's own actions; 2r + 1: the partner's after the context
            _, info = env.reset(seed=[int(episodes[pairs[r][0]].seed) for r in rows for _ in range(2)])
            raw = np.stack(
                [
                    a
                    for r in rows
                    for a in (
                        episodes[pairs[r][0]].actions[:end],
                        swapped_actions(episodes[pairs[r][0]], episodes[pairs[r][1]], cfg, k),
                    )
                ]
            )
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
            raise SwapReferenceError(
                f"episode {ep.episode_id} was not collected in Meta-World (source "
                f"{ep.source!r}): only Meta-World episodes can be replayed"
            )
        if ep.seed is None or ep.states is None:
            raise SwapReferenceError(f"episode {ep.episode_id} has no seed or states: it cannot be replayed")


def _report_pairs(episodes: Sequence[Episode], report: FidelityReport) -> tuple[list[Episode], list[tuple[int, int]]]:
    """``report``'s episodes in its order (from ``episodes``, those `fidelity` scored) and its swap pairs."""
    by_id = {e.episode_id: e for e in episodes}
    pairs = list(zip(report.paired, report.partners))
    if not pairs:
        raise SwapReferenceError(
            "no swapped pairs in the report (fidelity ran without swaps, or no task has two episodes)"
        )
    return [by_id[eid] for eid in report.episodes], pairs


def simulate_report(wm: WorldModel, episodes: Sequence[Episode], report: FidelityReport) -> dict[str, np.ndarray]:
    """`simulated_swaps` of ``report``'s pairs."""
    eps, pairs = _report_pairs(episodes, report)
    return simulated_swaps(wm, eps, pairs, report.config)


def swap_reference(
    wm: WorldModel,
    episodes: Sequence[Episode],
    report: FidelityReport,
    simulated: dict[str, np.ndarray] | None = None,
    target_sensitivity: float = 2.0,
) -> dict:
    """The simulator's view of ``report``'s swaps (``episodes``: those `fidelity` scored).
    ``simulated``: `simulate_report` of a report with the same pairs (it does not depend on the
    model: pass it to score several models or guidance scales on one replay). ``target_sensitivity``:
    the sensitivity for which the blur a following model may have is searched."""
    cfg = report.config
    eps, pairs = _report_pairs(episodes, report)
    sim = simulated_swaps(wm, eps, pairs, cfg) if simulated is None else simulated
    if sim["state_error"].max() > REPLAY_TOLERANCE:
        worst = int(sim["state_error"].argmax())
        raise SwapReferenceError(
            f"the simulator does not reproduce episode {eps[pairs[worst][0]].episode_id} from its "
            f"seed (state differs by {sim['state_error'].max():.2e} at the last context frame): "
            "another task setup or simulator version than the recording's?"
        )
    c, k, rows = cfg.context, wm.frame_skip, [i for i, _ in pairs]
    own = sim["own"][:, c:]
    # Errors are scored as `fidelity` scores the model: against the recordings, in their moving region.
    recorded = report.true[rows]
    rec_last = np.stack([eps[i].frames[(cfg.start + c - 1) * k] for i in rows])
    idx = (cfg.start + c + np.arange(cfg.frames)) * k
    rec_masks = None if any(eps[i].masks is None for i in rows) else np.stack([eps[i].masks[idx] for i in rows])
    region = moving_region(recorded, rec_last, rec_masks, cfg.moving_threshold)
    perfect_own, perfect_swapped = reconstruct(wm, own), reconstruct(wm, sim["swapped"])
    perfect, perfect_sw = (
        _mean(region_mse(perfect_own, recorded, region)),
        _mean(region_mse(perfect_swapped, recorded, region)),
    )
    effect_per_frame = region_mse(sim["swapped"], own, region)  # render against render: the recordings are lossy
    effect = _mean(effect_per_frame)
    model_error = _mean(report.model["moving_mse"][rows])
    divergence_per_frame = region_mse(report.swapped_generated, report.generated[rows], region)
    blur_own, blur_swapped, blurred = _blurred_following(
        perfect_own,
        perfect_swapped,
        recorded,
        region,
        nanmean(report.model["moving_mse"][rows], axis=0),
        target_sensitivity,
    )
    # Which reality each rollout resembles, the episode's or the swap's (renders both, in the
    # pixels either moves): a model that ignores its actions stays with the episode's.
    own_last = sim["own"][:, c - 1]
    either = moving_region(own, own_last, rec_masks, cfg.moving_threshold) | moving_region(
        sim["swapped"], own_last, None, cfg.moving_threshold
    )

    def nearer_swap(rollouts: np.ndarray) -> np.ndarray:
        """(P, n) 1.0 where a rollout frame is nearer the swapped reality than the episode's; NaN
        where it is as near both (the realities still agree) or neither moves."""
        to_swap, to_own = region_mse(rollouts, sim["swapped"], either), region_mse(rollouts, own, either)
        return np.where(np.isnan(to_swap) | (to_swap == to_own), np.nan, (to_swap < to_own).astype(float))

    model_nearer = nearer_swap(report.swapped_generated)
    # Per generated frame: the swap's true effect beside how far the model's swapped rollouts
    # move from its own error (its response, if errors add) and from its own frames.
    response = report.swapped["moving_mse"] - report.model["moving_mse"][rows]
    return {
        "pairs": len(pairs),
        "replay_state_error": float(sim["state_error"].max()),
        "recording_vs_render/mse": float((((own.astype(np.float32) - recorded) / 255) ** 2).mean()),
        "swap_effect/moving_mse": effect,
        "perfect_model/moving_mse": perfect,
        "perfect_model/swapped_moving_mse": perfect_sw,
        "perfect_model/action_sensitivity": ratio(perfect_sw, perfect),
        "model/moving_mse": model_error,
        "model/divergence": _mean(divergence_per_frame),
        "following_model/action_sensitivity": 1 + ratio(effect, model_error),
        **{f"blurred_following_model/{key}": v for key, v in blurred.items() if key not in ("per_frame", "curve")},
        "nearer_swap/model_swapped": _mean(model_nearer),
        "nearer_swap/model_own": _mean(nearer_swap(report.generated[rows])),
        "nearer_swap/blurred_following_swapped": _mean(nearer_swap(blur_swapped)),
        "nearer_swap/blurred_following_own": _mean(nearer_swap(blur_own)),
        "per_frame": jsonable(
            {
                "swap_effect": nanmean(effect_per_frame, axis=0).tolist(),
                "model_response": nanmean(response, axis=0).tolist(),
                "model_divergence": nanmean(divergence_per_frame, axis=0).tolist(),
                "model_swapped_nearer_swap": nanmean(model_nearer, axis=0).tolist(),
                **{f"blurred_following_{key}": v for key, v in blurred["per_frame"].items()},
            }
        ),
        "blur_curve": blurred["curve"],
    }


def _mean(v: np.ndarray) -> float:
    return float(nanmean(v))


def _blurred_following(
    own: np.ndarray,
    swapped: np.ndarray,
    recorded: np.ndarray,
    region: np.ndarray,
    error_per_frame: np.ndarray,
    target_sensitivity: float,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """The perfect model's ``own`` and ``swapped`` frames (P, n, H, W, 3), blurred frame by
    frame until their error against ``recorded`` in ``region`` is ``error_per_frame`` (n,), the
    model's: those blurred frames and their scores. Also the one blur for all frames at
    which the sensitivity falls to ``target_sensitivity`` (NaN if no blur up to MAX_BLUR does),
    and a table of sensitivity against blur."""

    def errors(sigma: float | np.ndarray) -> tuple[float, float]:
        """Blurred by ``sigma`` (or per frame): the error under the true and the swapped actions."""
        return (
            _mean(region_mse(_blur(own, sigma), recorded, region)),
            _mean(region_mse(_blur(swapped, sigma), recorded, region)),
        )

    def sensitivity(sigma: float) -> float:
        error, swapped_error = errors(sigma)
        return ratio(swapped_error, error)

    # Blurring only loses detail, so the error grows with sigma; the sensitivity is assumed to
    # fall with it (checked: `curve`), so its negation is searched.
    sigma = np.array(
        [
            _first_sigma(
                lambda s: _mean(region_mse(_blur(own[:, f], s), recorded[:, f], region[:, f])),  # noqa: B023
                error_per_frame[f],
            )
            for f in range(own.shape[1])
        ]
    )
    blur_own, blur_swapped = _blur(own, sigma), _blur(swapped, sigma)
    error = _mean(region_mse(blur_own, recorded, region))
    swapped_error = _mean(region_mse(blur_swapped, recorded, region))
    divergence = region_mse(blur_swapped, blur_own, region)
    at_target = _first_sigma(lambda s: -sensitivity(s), -target_sensitivity)
    at_error, at_swapped_error = errors(at_target)
    if not ratio(at_swapped_error, at_error) <= target_sensitivity:  # not reached within MAX_BLUR (or undefined)
        at_target = at_error = float("nan")
    curve = [dict(zip(("blur_sigma", "moving_mse", "swapped_moving_mse"), (s, *errors(s)))) for s in BLUR_CURVE]
    return (
        blur_own,
        blur_swapped,
        {
            "blur_sigma": float(sigma.mean()),
            "moving_mse": error,
            "swapped_moving_mse": swapped_error,
            "action_sensitivity": ratio(swapped_error, error),
            "divergence": _mean(divergence),
            "target_sensitivity": target_sensitivity,
            "blur_sigma_at_target": at_target,
            "moving_mse_at_target": at_error,
            "per_frame": jsonable({"divergence": nanmean(divergence, axis=0).tolist(), "blur_sigma": sigma.tolist()}),
            "curve": jsonable(
                [{**row, "action_sensitivity": ratio(row["swapped_moving_mse"], row["moving_mse"])} for row in curve]
            ),
        },
    )


def _blur(frames: np.ndarray, sigma: float | np.ndarray) -> np.ndarray:
    """uint8 frames (..., H, W, 3) blurred with a Gaussian of ``sigma`` pixels; an array of
    sigmas blurs frames (B, T, H, W, 3) frame by frame, sigma[t] for frame t."""
    if np.ndim(sigma):
        return np.stack([_blur(frames[:, t], s) for t, s in enumerate(sigma)], axis=1)
    if not sigma > 0:  # (NaN: a frame whose error is undefined is left as it is)
        return frames
    spatial = (0,) * (frames.ndim - 3) + (sigma, sigma, 0)
    return np.clip(np.rint(gaussian_filter(frames.astype(np.float32), spatial, mode="nearest")), 0, 255).astype(
        np.uint8
    )


def _first_sigma(f: Callable[[float], float], target: float, iters: int = 16) -> float:
    """The smallest blur sigma in [0, MAX_BLUR] at which ``f``, assumed non-decreasing in sigma,
    reaches ``target``, by bisection: 0 if it does unblurred, MAX_BLUR if it never does, NaN if
    ``f`` or ``target`` is undefined."""
    start = f(0.0)
    if not (np.isfinite(target) and np.isfinite(start)):
        return float("nan")
    if start >= target:
        return 0.0
    if f(MAX_BLUR) < target:
        return MAX_BLUR
    lo, hi = 0.0, MAX_BLUR
    for _ in range(iters):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if f(mid) < target else (lo, mid)
    return hi
