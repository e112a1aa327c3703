"""Reward models learnt from preferences."""

from clarify.reward.ensemble import EnsembleMLP, RewardConfig, RewardTrainer, bradley_terry_loss

__all__ = ["EnsembleMLP", "RewardConfig", "RewardTrainer", "bradley_terry_loss"]
