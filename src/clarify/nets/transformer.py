"""The project's one transformer stack: pre-LayerNorm attention blocks (post-LN on request) with generator-driven
dropout.

Used by CLARIFY's encoder/decoder (``clarify.embedding.encoder``), the Preference Transformer
(``clarify.reward.pt``) and OPPO (``clarify.policy.oppo``), so every transformer in the project
shares the same speed work:

- one fused QKV projection per block;
- in training with dropout, attention as ``baddbmm -> softmax -> bmm`` with a cheap
  16-bit-integer dropout mask drawn from the caller's ``torch.Generator`` (SDPA's fused dropout
  would read the global RNG);
- without active dropout (eval, or p = 0), ``scaled_dot_product_attention`` (fused kernel);
- callers run under CPU bf16 autocast when their config asks for it (weights and the residual
  stream stay fp32).

There is no padding mask: every caller feeds full, unpadded sequences (PT relabels the first
steps of an episode from the episode's first window instead of left-padding, see
``clarify.reward.pt``; OPPO plays its first steps with a shorter context).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from clarify.nets.precision import cpu_bf16_support  # the project's one bf16 probe, re-exported here

ACTIVATIONS = {"relu": F.relu, "gelu": lambda x, inplace=False: F.gelu(x)}
"""Feed-forward activations by config name (each accepts ``inplace``)."""


# ----------------------------------------------------------------------------------------------
# Dropout with an explicit generator


def dropout_multiplier(
    shape: tuple[int, ...], p: float, generator: torch.Generator | None, device, dtype
) -> torch.Tensor:
    """Inverted-dropout multiplier of ``shape`` (0 or 1/(1-p)), drawn from ``generator``.

    Each element uses 16 random bits (four per int64 draw), about 6x faster on CPU than
    ``bernoulli_``; the drop probability is rounded to a multiple of 2**-16 (0.1 -> 0.100006).
    A float multiplier (one multiply forward, one backward) measured faster than a bool mask.
    """
    numel = math.prod(shape)
    words = torch.randint(
        -(2**63), 2**63 - 1, ((numel + 3) // 4,), dtype=torch.int64, device=device, generator=generator
    )
    bits = words.view(torch.int16)[:numel].view(shape)
    drop_count = round(p * 65536)
    keep = bits >= drop_count - 32768
    return keep.to(dtype).mul_(65536.0 / (65536 - drop_count))


def dropout(x: torch.Tensor, p: float, training: bool, generator: torch.Generator | None) -> torch.Tensor:
    """Inverted dropout with an explicit generator."""
    if not training or p == 0.0:
        return x
    return x * dropout_multiplier(tuple(x.shape), p, generator, x.device, x.dtype)


# ----------------------------------------------------------------------------------------------
# Transformer


class TransformerBlock(nn.Module):
    """Pre-LayerNorm block: x + Drop(Attn(LN(x))), then x + Drop(FFN(LN(x))); with ``norm="post"`` the
    post-LayerNorm block of the original Transformer and BERT: LN(x + Drop(Attn(x))), then LN(x + Drop(FFN(x))).

    ``width`` is the model width (split over ``n_heads``), ``ffn_dim`` the feed-forward width,
    ``dropout`` the rate on attention probabilities and both residual branches, ``activation`` a
    key of ``ACTIVATIONS`` and ``causal`` whether position t attends only to positions <= t. Both
    forms hold the same parameters and draw the same dropout masks in the same order.
    """

    def __init__(
        self,
        width: int,
        n_heads: int,
        ffn_dim: int,
        dropout: float,
        activation: str,
        causal: bool,
        norm: str = "pre",
    ):
        super().__init__()
        if width % n_heads:
            raise ValueError(f"width {width} is not divisible by n_heads {n_heads}")
        if norm not in ("pre", "post"):
            raise ValueError(f"norm must be 'pre' or 'post', got {norm!r}")
        self.n_heads = n_heads
        self.head_dim = width // n_heads
        self.causal = causal
        self.norm = norm
        self.p = dropout
        self.act = ACTIVATIONS[activation]
        self.ln_attn = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.attn_out = nn.Linear(width, width)
        self.ln_ffn = nn.LayerNorm(width)
        self.ffn_in = nn.Linear(width, ffn_dim)
        self.ffn_out = nn.Linear(ffn_dim, width)

    def attention(self, x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        n, t, width = x.shape
        # (n, t, 3 * width) -> three (n, heads, t, head_dim) views of one projection
        q, k, v = self.qkv(x).view(n, t, 3, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        if self.training and self.p > 0.0:
            # Attention dropout with our own generator: SDPA's fused dropout would use the global RNG.
            q, k, v = (y.reshape(n * self.n_heads, t, self.head_dim) for y in (q, k, v))
            scores = torch.baddbmm(
                _attention_bias(t, self.causal, x),
                q,
                k.transpose(1, 2),
                beta=1.0 if self.causal else 0.0,
                alpha=self.head_dim**-0.5,
            )
            probs = torch.softmax(scores, dim=-1)
            probs = dropout(probs, self.p, True, generator)
            out = torch.bmm(probs, v).view(n, self.n_heads, t, self.head_dim)
        else:
            out = F.scaled_dot_product_attention(q, k, v, is_causal=self.causal)
        return self.attn_out(out.transpose(1, 2).reshape(n, t, width))

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        if self.norm == "post":
            x = self.ln_attn(x + dropout(self.attention(x, generator), self.p, self.training, generator))
            hidden = self.ffn_out(self.act(self.ffn_in(x), inplace=True))
            return self.ln_ffn(x + dropout(hidden, self.p, self.training, generator))
        x = x + dropout(self.attention(self.ln_attn(x), generator), self.p, self.training, generator)
        hidden = self.ffn_out(self.act(self.ffn_in(self.ln_ffn(x)), inplace=True))
        return x + dropout(hidden, self.p, self.training, generator)


def _attention_bias(t: int, causal: bool, like: torch.Tensor) -> torch.Tensor:
    """Additive attention bias broadcast over batch x heads: -inf above the diagonal if causal
    (ignored, via ``beta=0``, when not)."""
    if not causal:
        return like.new_empty(1, 1, 1).expand(1, t, t)
    return torch.full((t, t), float("-inf"), device=like.device, dtype=like.dtype).triu_(1).unsqueeze(0)


@torch.no_grad()
def init_gpt_weights(module: nn.Module, generator: torch.Generator) -> None:
    """GPT-2/BERT initialisation of one module: N(0, 0.02) weights, zero biases, unit LayerNorms.

    Apply to every module (``for m in model.modules()``) of a model built on the meta device and
    materialised with ``to_empty``, so initialisation draws only from ``generator``.
    """
    if isinstance(module, (nn.Linear, nn.Embedding)):
        module.weight.normal_(0.0, 0.02, generator=generator)
        if isinstance(module, nn.Linear) and module.bias is not None:
            module.bias.zero_()
    elif isinstance(module, nn.LayerNorm):
        module.weight.fill_(1.0)
        module.bias.zero_()


def use_cpu_bf16(mode: str, device: torch.device) -> bool:
    """Whether a ``bf16`` config value ("off", "on", "auto") turns on CPU bf16 autocast on ``device``."""
    return device.type == "cpu" and (mode == "on" or (mode == "auto" and cpu_bf16_support() is not None))
