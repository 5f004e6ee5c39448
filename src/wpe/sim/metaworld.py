"""Meta-World (v3) adapter: ground-truth frames, segmentation masks, states and success.

Rendering uses a ``mujoco.Renderer`` of our own with shadows, multisampling and reflections
off, which is ~10x faster on CPU than the environment's ``render_mode="rgb_array"``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; must precede the mujoco import

from dataclasses import dataclass
from types import TracebackType

import mujoco
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

from wpe.data.episode import MASK_BACKGROUND, MASK_OBJECT, MASK_ROBOT
from wpe.errors import WpeError
from wpe.sim.base import Observation, checked_action

INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "dunk the basketball into the basket",
    "bin-picking-v3": "pick the puck from one bin and place it into the other bin",
    "box-close-v3": "grasp the cover and close the box with it",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top, behind a wall",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "press the button behind a wall",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial 180 degrees",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by rotating the lock clockwise",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by rotating the lock counter-clockwise",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "open the drawer",
    "faucet-close-v3": "turn the faucet handle clockwise to close it",
    "faucet-open-v3": "turn the faucet handle counter-clockwise to open it",
    "hammer-v3": "hammer the nail into the wall",
    "hand-insert-v3": "insert the gripper into the hole",
    "handle-press-side-v3": "press the handle down sideways",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up sideways",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "peg-insert-side-v3": "insert the peg sideways into the hole",
    "peg-unplug-side-v3": "unplug the peg sideways",
    "pick-out-of-hole-v3": "pick the puck up out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "pick-place-wall-v3": "pick up the puck and place it at the goal, over a wall",
    "plate-slide-back-side-v3": "slide the plate sideways back into the cabinet",
    "plate-slide-back-v3": "slide the plate back into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-v3": "slide the plate into the cabinet",
    "push-back-v3": "push the puck back to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck to the goal, around a wall",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position, over a wall",
    "shelf-place-v3": "pick up the puck and place it onto the shelf",
    "soccer-v3": "kick the soccer ball into the goal",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "stick-push-v3": "grasp the stick and push the box with it",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-close-v3": "push the window closed",
    "window-open-v3": "push the window open",
}

# Cameras whose images come out upside-down (checked on rendered frames).
_FLIPPED_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})
# Root body of the Sawyer (pedestal, arm, hand, fingers are all its descendants).
_ROBOT_ROOT = "base"
# Bodies of the shared scene (metaworld/assets/scene/basic_scene.xml) plus the mocap
# target; their subtrees, and geoms on the world body itself (the floor), are background.
_SCENE_BODIES = ("tablelink", "RetainingWall", "mocap")


class MetaWorldError(WpeError, ValueError):
    """An unknown Meta-World task or camera was asked for."""


@dataclass
class MetaWorldConfig:
    task: str
    camera: str = "corner2"
    resolution: int = 64
    fovy: float | None = 40.0  # vertical field of view in degrees (zoom); None keeps the model's
    max_steps: int = 150
    masks: bool = True
    # Radius (m) of the task's goal site drawn as a translucent blue sphere, for instance the
    # task's success distance (reach: 0.05); a task without a goal site (button-press) is drawn as
    # usual. None keeps Meta-World's marker: on reach a 2 cm red dot, about one pixel at 64 px and
    # often behind the red arm (docs/evaluation.md: what that does to a judge). Rendering only:
    # sites do not collide, the physics is the same.
    goal_marker: float | None = None

    def __post_init__(self) -> None:
        if self.goal_marker is not None and not self.goal_marker > 0:
            raise MetaWorldError(f"goal_marker must be a radius > 0 (m) or None, got {self.goal_marker}")

    def render(self) -> dict[str, float | None]:
        """The render options (`RENDER_OPTIONS`) that differ from the defaults: what a dataset of
        these frames records, so a simulator can match them. Empty for the default render, as in
        datasets from before it was recorded."""
        return {k: getattr(self, k) for k in RENDER_OPTIONS if getattr(self, k) != DEFAULT_RENDER[k]}


# Options of how frames look beyond camera and resolution (which datasets record on their own).
RENDER_OPTIONS = ("fovy", "goal_marker")
DEFAULT_RENDER = {k: MetaWorldConfig.__dataclass_fields__[k].default for k in RENDER_OPTIONS}


GOAL_MARKER_RGBA = (0.1, 0.4, 1.0, 0.45)  # blue, which no robot part or task object of metaworld-5 is


def _body_labels(model: mujoco.MjModel) -> np.ndarray:
    """MASK_* label of every body, from the body tree: robot subtree, scene, or task object."""
    robot = model.body(_ROBOT_ROOT).id
    scene = {model.body(name).id for name in _SCENE_BODIES}
    labels = np.full(model.nbody, MASK_OBJECT, dtype=np.uint8)
    labels[0] = MASK_BACKGROUND
    for b in range(1, model.nbody):
        a = b
        while a not in (0, robot) and a not in scene:
            a = int(model.body_parentid[a])
        if a == robot:
            labels[b] = MASK_ROBOT
        elif a in scene:
            labels[b] = MASK_BACKGROUND
    return labels


class MetaWorldSim:
    """One Meta-World task, reset per seed, rendered from one fixed camera."""

    action_dim = 4
    action_names = ("dx", "dy", "dz", "gripper")

    def __init__(self, config: MetaWorldConfig):
        key = f"{config.task}-goal-observable"
        if key not in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
            valid = ", ".join(sorted(INSTRUCTIONS))
            raise MetaWorldError(f"unknown Meta-World task {config.task!r}; valid tasks: {valid}")
        self.config = config
        self.instruction = INSTRUCTIONS[config.task]
        # Passing a seed makes the constructor restore the global numpy RNG it reseeds.
        self._env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key](seed=0)
        model = self._env.model
        self._cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, config.camera)
        if self._cam < 0:
            self._env.close()
            cams = [model.camera(i).name for i in range(model.ncam)]
            raise MetaWorldError(f"unknown Meta-World camera {config.camera!r}; valid cameras: {', '.join(cams)}")
        # Per-seed initial configurations come from env.np_random, reseeded in reset().
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        self._env.max_path_length = config.max_steps  # the env asserts past this
        self.fps = 1.0 / (model.opt.timestep * self._env.frame_skip)  # control steps per second

        if config.fovy is not None:
            model.cam_fovy[self._cam] = config.fovy
        goal = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
        if config.goal_marker is not None and goal >= 0:
            model.site_size[goal, 0] = config.goal_marker
            model.site_rgba[goal] = GOAL_MARKER_RGBA
        model.light_castshadow[:] = 0
        model.vis.quality.offsamples = 0
        self._renderer: mujoco.Renderer | None = mujoco.Renderer(model, config.resolution, config.resolution)
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._flip = config.camera in _FLIPPED_CAMERAS

        body_labels = _body_labels(model)
        self._geom_labels = body_labels[model.geom_bodyid]
        # Sites that render are markers: goal sites hang off the world body but are task targets.
        on_robot = body_labels[model.site_bodyid] == MASK_ROBOT
        self._site_labels = np.where(on_robot, MASK_ROBOT, MASK_OBJECT).astype(np.uint8)
        self._t: int | None = None

    def reset(self, seed: int) -> Observation:
        """Start an episode; the same seed gives the same initial configuration and frames."""
        if seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")
        self._env.seed(seed)
        state, _ = self._env.reset()
        if self.config.goal_marker is not None:
            # Meta-World's reset moves the goal site without updating its world position, so the first
            # frame would draw the goal where the previous episode had it (one stale pixel at the
            # default render, kept so its frames stay those of the shipped data). Kinematics only:
            # the next step starts from the same state either way.
            mujoco.mj_forward(self._env.model, self._env.data)
        self._t = 0
        return self._observe(state)

    def step(self, action: np.ndarray) -> tuple[Observation, bool]:
        """Apply a 4-D action (xyz delta, gripper) in [-1, 1]; return the observation and success."""
        a = checked_action(self._t, self.config.max_steps, action, self.action_dim)
        state, _, _, _, info = self._env.step(a)
        self._t += 1
        return self._observe(state), bool(info["success"])

    def _observe(self, state: np.ndarray) -> Observation:
        r = self._renderer
        if r is None:
            raise RuntimeError("MetaWorldSim is closed")
        r.update_scene(self._env.data, camera=self._cam)
        frame = r.render()
        mask = None
        if self.config.masks:
            r.enable_segmentation_rendering()
            seg = r.render()  # (H, W, 2): object id, object type; -1 where nothing was drawn
            r.disable_segmentation_rendering()
            mask = self._labels(seg[..., 0], seg[..., 1])
        if self._flip:
            frame = frame[::-1, ::-1]
            mask = None if mask is None else mask[::-1, ::-1]
        return Observation(
            frame=np.ascontiguousarray(frame),
            mask=None if mask is None else np.ascontiguousarray(mask),
            state=np.asarray(state, dtype=np.float32),
        )

    def project(self, points: np.ndarray, fovy: float | None = None) -> np.ndarray:
        """(N, 2) float (row, column) in this sim's frames of world points (N, 3) (m) at the current
        state, pixel centres at integers; NaN for points behind the camera. Off-frame points fall
        outside [-0.5, resolution - 0.5). ``fovy``: as this camera would see them at that field of
        view (default: its own)."""
        data, cam = self._env.data, self._cam
        # Camera axes in world coordinates are the columns of cam_xmat: x right, y up, looking down -z.
        local = (np.asarray(points, np.float64) - data.cam_xpos[cam]) @ data.cam_xmat[cam].reshape(3, 3)
        depth = -local[:, 2]
        fovy = self._env.model.cam_fovy[cam] if fovy is None else fovy
        scale = 1.0 / np.tan(np.deg2rad(fovy) / 2)  # square frames: one scale
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = local[:, 0] / depth * scale, local[:, 1] / depth * scale  # [-1, 1] across the frame
        n = self.config.resolution
        pixels = np.stack([(1 - y) * n / 2 - 0.5, (1 + x) * n / 2 - 0.5], axis=1)
        if self._flip:
            pixels = n - 1 - pixels
        pixels[depth <= 0] = np.nan
        return pixels

    def _labels(self, objid: np.ndarray, objtype: np.ndarray) -> np.ndarray:
        mask = np.full(objid.shape, MASK_BACKGROUND, dtype=np.uint8)
        geom = objtype == mujoco.mjtObj.mjOBJ_GEOM
        site = objtype == mujoco.mjtObj.mjOBJ_SITE
        mask[geom] = self._geom_labels[objid[geom]]
        mask[site] = self._site_labels[objid[site]]
        return mask

    def close(self) -> None:
        """Free the renderer's GL context and the environment; safe to call twice."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
            self._env.close()

    def __enter__(self) -> MetaWorldSim:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
