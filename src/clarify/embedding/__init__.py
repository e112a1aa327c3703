"""CLARIFY's preference-aware trajectory embedding: encoder/decoder, the four losses, the trainer."""

from clarify.embedding.encoder import EncoderDecoder
from clarify.embedding.losses import (
    ambiguity_loss,
    l2_distance,
    norm_loss,
    ordered_pairs,
    quadrilateral_loss,
    recon_loss,
    total_loss,
)
from clarify.embedding.trainer import EncoderTrainer

__all__ = [
    "EncoderDecoder",
    "EncoderTrainer",
    "ambiguity_loss",
    "l2_distance",
    "norm_loss",
    "ordered_pairs",
    "quadrilateral_loss",
    "recon_loss",
    "total_loss",
]
