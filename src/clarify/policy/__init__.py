"""Offline policy learning (IQL) and evaluation rollouts."""

from clarify.policy.evaluate import PolicyEvaluator, evaluate_policy
from clarify.policy.iql import FastIQL, IQLPolicy, IQLResult, ReferenceIQL, train_iql

__all__ = ["FastIQL", "IQLPolicy", "IQLResult", "PolicyEvaluator", "ReferenceIQL", "evaluate_policy", "train_iql"]
