"""Reward models that judge task success from video: a VLM judge, a learned classifier, the oracle."""

from wpe.reward.base import OracleReward, RewardError, RewardModel, Verdict

__all__ = ["RewardModel", "Verdict", "RewardError", "OracleReward"]
