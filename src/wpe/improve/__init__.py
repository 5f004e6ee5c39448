"""`wpe improve`: fine-tune a pixel policy by on-policy RL in any environment wpe evaluates in (a world
model or the true simulator), and measure beside it what the training really bought.

policy.py    a BC checkpoint as the mean of a Gaussian policy (log-probabilities for policy gradients)
grpo.py      group-relative advantages, the clipped objective, the KL to the starting policy
rollouts.py  a batch of stochastic (or mean) rollouts in a rollout env, every decision recorded
arena.py     where rollouts run and are judged: a world model, Meta-World, the gridworld
curves.py    evaluation points: values, lift, exploitability, the calibrated value, early stopping
loop.py      the resumable training loop
"""
