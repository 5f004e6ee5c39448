"""Blockwise-autoregressive generation with the world model, and interactive rollouts.

Importing this package registers two gymnasium vector environments (``gymnasium.make_vec``):

- ``wpe/WorldModel-v0``: `wpe.rollout.env.WorldModelEnv` (kwargs: ``world_model`` = a run
  directory or `WorldModel`, and its keyword options);
- ``wpe/MetaWorld-v0``: `wpe.sim.vector.MetaWorldVectorEnv` (kwargs: ``task``, ``frame_skip``, ...).
"""

from __future__ import annotations

WORLD_MODEL_ENV_ID = "wpe/WorldModel-v0"
METAWORLD_ENV_ID = "wpe/MetaWorld-v0"


def register_envs() -> None:
    """Register both environments with gymnasium (idempotent)."""
    import gymnasium

    for env_id, entry in (
        (WORLD_MODEL_ENV_ID, "wpe.rollout.env:make_env"),
        (METAWORLD_ENV_ID, "wpe.sim.vector:make_env"),
    ):
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, vector_entry_point=entry)


register_envs()
