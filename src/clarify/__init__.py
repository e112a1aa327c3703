"""clarify-pbrl: offline preference-based RL with ambiguous feedback (CLARIFY, ICML 2025)."""

from clarify.errors import ClarifyError

__all__ = ["ClarifyError"]
__version__ = "0.1.0"
