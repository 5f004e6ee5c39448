"""Ground-truth simulators: Meta-World (MuJoCo) in `metaworld`, a numpy gridworld in `gridworld`,
and what both share in `base`.

Import the module you need: this package imports none of them, so the gridworld works without mujoco.
"""
