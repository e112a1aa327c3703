"""Reward models learnt from preferences."""

from clarify.reward.ensemble import EnsembleMLP, RewardTrainer, bradley_terry_loss

__all__ = ["EnsembleMLP", "RewardTrainer", "bradley_terry_loss"]
