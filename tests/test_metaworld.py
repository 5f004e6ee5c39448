"""The Meta-World adapter on the real simulator and real renders, and the scripted policies."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from wpe.data.episode import MASK_OBJECT, MASK_ROBOT
from wpe.policies import ExpertPolicy, RandomPolicy
from wpe.sim.metaworld import INSTRUCTIONS, MetaWorldConfig, MetaWorldError, MetaWorldSim


@pytest.fixture(scope="module")
def push():
    with MetaWorldSim(MetaWorldConfig("push-v3")) as sim:
        yield sim


def rollout(sim: MetaWorldSim, seed: int, steps: int = 10):
    policy = ExpertPolicy(sim.config.task, noise=0.3, seed=seed)
    obs = [sim.reset(seed)]
    for _ in range(steps):
        obs.append(sim.step(policy.act(obs[-1]))[0])
    return obs


def test_same_seed_same_episode_and_seeds_differ(push: MetaWorldSim):
    a = rollout(push, 3)
    other = rollout(push, 4)  # a different episode in between must not leak into the next
    b = rollout(push, 3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.frame, y.frame)
        np.testing.assert_array_equal(x.state, y.state)
        np.testing.assert_array_equal(x.mask, y.mask)
    assert not np.array_equal(a[0].state, other[0].state)
    assert not np.array_equal(a[0].frame, other[0].frame)
    obs = a[0]
    assert obs.frame.shape == (64, 64, 3) and obs.frame.dtype == np.uint8
    assert obs.mask.shape == (64, 64) and obs.mask.dtype == np.uint8
    assert obs.state.shape == (39,) and obs.state.dtype == np.float32


def test_global_numpy_rng_untouched():
    before = np.random.get_state()[1].copy()
    with MetaWorldSim(MetaWorldConfig("reach-v3", masks=False)) as sim:
        sim.reset(1)
        sim.step(np.zeros(4))
    np.testing.assert_array_equal(np.random.get_state()[1], before)


def _pixel(sim: MetaWorldSim, point: np.ndarray) -> tuple[int, int]:
    """Where a world point lands in the (flipped) image, by pinhole projection."""
    data, res = sim._env.data, sim.config.resolution
    d = data.cam_xmat[sim._cam].reshape(3, 3).T @ (point - data.cam_xpos[sim._cam])
    f = res / 2 / np.tan(np.deg2rad(sim._env.model.cam_fovy[sim._cam]) / 2)
    col, row = res / 2 + f * d[0] / -d[2], res / 2 - f * d[1] / -d[2]
    return res - 1 - int(row), res - 1 - int(col)  # corner2 is flipped on both axes


@pytest.mark.parametrize("task", ["push-v3", "button-press-v3"])
def test_masks_put_robot_and_object_where_they_are(task: str):
    with MetaWorldSim(MetaWorldConfig(task, resolution=128)) as sim:
        obs = sim.reset(0)
        body = sim._env.data.body
        # The finger pads (the hand's origin sits in the gap between them) and the task object.
        points = [(MASK_ROBOT, body("leftpad").xpos), (MASK_ROBOT, body("rightpad").xpos)]
        points.append((MASK_OBJECT, body("obj" if task == "push-v3" else "button").xpos))
        for label, point in points:
            row, col = _pixel(sim, point)
            assert (obs.mask[row - 2 : row + 3, col - 2 : col + 3] == label).any(), (label, row, col)
            assert (obs.mask == label).sum() > 20
        # The arm is red: most robot pixels are reddish, few background pixels are.
        f = obs.frame.astype(int)
        red = (f[..., 0] > f[..., 1] + 40) & (f[..., 0] > f[..., 2] + 40)
        assert red[obs.mask == MASK_ROBOT].mean() > 0.6


def test_noiseless_expert_succeeds_on_reach():
    with MetaWorldSim(MetaWorldConfig("reach-v3", masks=False)) as sim:
        policy = ExpertPolicy("reach-v3", noise=0.0, seed=0)
        obs, success = sim.reset(0), False
        for _ in range(sim.config.max_steps):
            obs, success = sim.step(policy.act(obs))
            if success:
                break
        assert success


def test_policies_are_deterministic_and_in_range(push: MetaWorldSim):
    obs = push.reset(0)
    for make in (lambda: ExpertPolicy("push-v3", noise=0.5, seed=7), lambda: RandomPolicy(4, seed=7)):
        p, q = make(), make()
        a = np.stack([p.act(obs) for _ in range(20)])
        np.testing.assert_array_equal(a, np.stack([q.act(obs) for _ in range(20)]))
        p.reset()
        np.testing.assert_array_equal(a[0], p.act(obs))
        assert a.dtype == np.float32 and a.shape == (20, 4) and np.abs(a).max() <= 1.0


def test_every_task_has_an_instruction():
    assert len(INSTRUCTIONS) == 50 and INSTRUCTIONS["push-v3"] == "push the puck to the goal"


def test_unknown_task_or_camera_lists_valid_names():
    with pytest.raises(MetaWorldError, match="valid tasks: .*push-v3"):
        MetaWorldSim(MetaWorldConfig("push-v9"))
    with pytest.raises(MetaWorldError, match="valid cameras: .*corner2"):
        MetaWorldSim(MetaWorldConfig("push-v3", camera="nope"))
    with pytest.raises(ValueError, match="valid tasks"):
        ExpertPolicy("push-v9", noise=0.0, seed=0)


def test_goal_marker_draws_the_goal_in_blue_and_changes_nothing_else():
    """Reach's goal, a red dot by a red arm, is drawn as a blue sphere; the same actions from the
    same seed give the same states, and outside the marker the same pixels."""
    runs = {}
    for marker in (None, 0.05):
        with MetaWorldSim(MetaWorldConfig("reach-v3", goal_marker=marker)) as sim:
            runs[marker] = rollout(sim, 7)
    for a, b in zip(runs[None], runs[0.05], strict=True):
        assert np.array_equal(a.state, b.state)

    def blue(frame):
        r, g, b = (frame[..., i].astype(int) for i in range(3))
        return (b > r + 60) & (b > g + 30)

    plain, marked = runs[None][1].frame, runs[0.05][1].frame
    # A sphere of 5 cm covers a few pixels, which are blue, and no other pixel changes.
    assert blue(plain).sum() == 0 and 5 <= blue(marked).sum() <= 40
    assert np.array_equal((plain != marked).any(-1), blue(marked))
    # It is drawn where the episode's goal is from the first frame on (`project` puts it there).
    # At another field of view (`project`'s fovy), as the camera zoomed to it draws them.
    with MetaWorldSim(MetaWorldConfig("reach-v3", goal_marker=0.05)) as sim:
        for fovy in (40.0, 25.0):
            with MetaWorldSim(MetaWorldConfig("reach-v3", goal_marker=0.05, fovy=fovy)) as drawn:
                for seed in range(3):
                    obs = drawn.reset(seed)
                    rows, cols = np.nonzero(blue(obs.frame))
                    centre = sim.project(obs.state[None, -3:], fovy=fovy)[0]
                    assert np.abs(centre - (rows.mean(), cols.mean())).max() < 1.0
    # A task without a goal site renders as without the option, so one render serves a suite of tasks.
    frames = []
    for marker in (None, 0.05):
        with MetaWorldSim(MetaWorldConfig("button-press-v3", goal_marker=marker)) as sim:
            frames.append(sim.reset(3).frame)
    assert np.array_equal(*frames)
    assert MetaWorldConfig("reach-v3").render() == {}
    assert MetaWorldConfig("reach-v3", fovy=25.0, goal_marker=0.05).render() == {"fovy": 25.0, "goal_marker": 0.05}
    with pytest.raises(MetaWorldError, match="goal_marker must be a radius > 0"):
        MetaWorldConfig("reach-v3", goal_marker=0.0)


def test_resolution_128_and_episode_limit():
    with MetaWorldSim(MetaWorldConfig("drawer-open-v3", resolution=128, max_steps=2)) as sim:
        obs = sim.reset(0)
        assert obs.frame.shape == (128, 128, 3) and obs.mask.shape == (128, 128)
        sim.step(np.zeros(4))
        sim.step(np.zeros(4))
        with pytest.raises(RuntimeError, match="max_steps"):
            sim.step(np.zeros(4))


def test_close_frees_the_renderer():
    sim = MetaWorldSim(MetaWorldConfig("reach-v3"))
    sim.reset(0)
    renderer = sim._renderer
    sim.close()
    with pytest.raises(RuntimeError, match="after close"):
        renderer.render()
    with pytest.raises(RuntimeError, match="closed"):
        sim.reset(0)
    sim.close()  # twice is fine


@pytest.mark.parametrize("perturb", ["offset", "stall", "drop", "explore"])
def test_perturbations_act_as_documented(push: MetaWorldSim, perturb: str):
    """On the real simulator: each perturbation changes the expert's actions only as its
    description says, keeps the expert's Gaussian noise stream, and replays from its seed."""
    horizon = 60
    policy = ExpertPolicy("push-v3", noise=0.3, seed=5, perturb=perturb, horizon=horizon)
    noisy = ExpertPolicy("push-v3", noise=0.3, seed=5, horizon=horizon)  # the same noise, unperturbed
    aimed = ExpertPolicy("push-v3", noise=0.3, seed=5, horizon=horizon)  # shown the shifted scene
    draws = 0.3 * np.random.default_rng(5).standard_normal((horizon, 4))  # the noise stream of seed 5
    obs, actions, same_noise, shifted = push.reset(11), [], [], []
    for _ in range(horizon):
        action = policy.act(obs)
        same_noise.append(noisy.act(obs))
        state = obs.state.copy()
        state[4:7] += policy.offset  # the puck
        state[-3:] += policy.offset  # the goal
        shifted.append(aimed.act(dataclasses.replace(obs, state=state)))
        actions.append(action)
        obs, _ = push.step(action)
    actions, same_noise = np.stack(actions), np.stack(same_noise)
    hit = policy.perturbed[:horizon]
    if perturb == "offset":
        assert not hit.any() and 0.04 <= np.linalg.norm(policy.offset) <= 0.10 and policy.offset[2] == 0
        assert np.abs(actions - same_noise).max() > 0.05  # it aims elsewhere: at the shifted scene
        np.testing.assert_allclose(actions, np.stack(shifted), atol=1e-6)
    else:
        assert hit.any() and not hit.all()
        np.testing.assert_array_equal(actions[~hit], same_noise[~hit])  # untouched steps: the noisy expert
        runs = np.flatnonzero(np.diff(np.r_[0, hit.astype(int), 0]))  # starts and ends of perturbed runs
        starts, ends = runs[::2], runs[1::2]
    if perturb == "stall":
        assert len(starts) == 1 and (ends[0] - starts[0] >= 20 or ends[0] == horizon)
        # Zero motion plus the noise the noisy expert draws on the same steps.
        np.testing.assert_allclose(actions[hit, :3], np.clip(draws[hit, :3], -1, 1), atol=1e-6)
    if perturb == "drop":
        assert len(starts) == 1 and starts[0] < horizon // 2 and ends[0] == horizon
        np.testing.assert_allclose(actions[hit, 3], np.clip(draws[hit, 3] - 1, -1, 1), atol=1e-6)
    if perturb == "explore":
        assert all(10 <= e - s <= 40 for s, e in zip(starts[:-1], ends[:-1], strict=True))
        assert not np.allclose(actions[hit], same_noise[hit])
    policy.reset()
    obs = push.reset(11)
    np.testing.assert_array_equal(policy.act(obs), actions[0])
    with pytest.raises(ValueError, match="unknown perturbation 'wobble'"):
        ExpertPolicy("push-v3", perturb="wobble")


def test_perturbation_schedules_over_many_seeds():
    """What each perturbation draws, over 200 seeds: the ranges its description promises."""
    horizon = 150

    def runs(hit: np.ndarray) -> list[tuple[int, int]]:
        edges = np.flatnonzero(np.diff(np.r_[0, hit.astype(int), 0]))
        return list(zip(edges[::2], edges[1::2], strict=True))

    drawn = {m: [ExpertPolicy("push-v3", seed=s, perturb=m, horizon=horizon) for s in range(200)] for m in
             ("offset", "stall", "drop", "explore")}  # fmt: skip
    radii = [np.linalg.norm(p.offset) for p in drawn["offset"]]
    assert 0.04 <= min(radii) < 0.05 and 0.09 < max(radii) <= 0.10
    stalls = [runs(p.perturbed)[0] for p in drawn["stall"]]
    assert all(len(runs(p.perturbed)) == 1 for p in drawn["stall"])
    to_end = [e == horizon + 1 for _, e in stalls]
    assert 0.35 < np.mean(to_end) < 0.65 and all(e - s == 20 for (s, e), end in zip(stalls, to_end) if not end)
    drops = [runs(p.perturbed)[0][0] for p in drawn["drop"]]
    assert max(drops) < horizon // 2 and min(drops) < horizon // 8 and max(drops) > horizon // 2 - horizon // 8
    share = np.mean([p.perturbed.mean() for p in drawn["explore"]])
    assert 0.4 < share < 0.6  # about half the steps
    segments = [e - s for p in drawn["explore"] for s, e in runs(p.perturbed)[:-1]]  # the last may be cut short
    assert min(segments) == 10 and max(segments) == 40
