"""CLARIFY's trajectory encoder z = f_phi(sigma) and action decoder a_hat = pi_phi'(s, z) (Section 4.3).

The paper follows HIM's Bi-directional Decision Transformer (Appendix C): a BERT-like encoder
(bidirectional attention, no causal mask) turns a whole segment into one embedding, and a GPT-like
decoder (causal attention) reconstructs the segment's actions from that embedding and the states
(Eq. recon). Unlike the reference code (NOTES.md, "Encoder mistakes") the encoder sees every
(state, action) pair of the segment and pools over all of its tokens, so z is a function of the
whole segment.

Architecture, both halves pre-LayerNorm transformers of width ``hidden_dim``:

- encoder token t: ``Linear([s_t, a_t]) + time_embedding(timestep_t)`` (``tokens="states"``:
  ``Linear(s_t)``, as in HIM's BDT); bidirectional blocks; final LayerNorm; mean over the
  segment's tokens; ``Linear -> z`` (``embedding_dim``; ``norm_form="sphere"``: then z / ||z||).
- decoder tokens: ``[Linear(z), Linear(s_0) + time(t_0), ..., Linear(s_{H-1}) + time(t_{H-1})]``;
  causal blocks; the action a_t is read from the output at s_t's position (it sees z and s_0..s_t);
  ``LayerNorm -> Linear -> tanh``.

Dropout (embedding, attention probabilities, both residual branches, as in GPT-2/BERT) draws its
masks from the ``torch.Generator`` passed to ``forward`` (``None`` falls back to torch's default
generator; ``EncoderTrainer`` always passes its own, so training never touches the global RNG).
Speed (see ``benchmarks/encoder_throughput.py``): one fused QKV projection per block, attention as
``baddbmm -> softmax -> bmm`` with a cheap 16-bit-integer dropout mask in training and
``scaled_dot_product_attention`` (fused kernel) when no dropout is active, and callers pack every
segment of a step into one batch. On CPU the step is matmul-bound, so most of the gain there
comes from bf16 autocast (``EncoderConfig.bf16``).
"""

from __future__ import annotations

import torch
from torch import nn

from clarify.configs import EncoderConfig
from clarify.nets.transformer import (  # noqa: F401 (dropout_multiplier re-exported for tests)
    ACTIVATIONS,
    TransformerBlock,
    dropout,
    dropout_multiplier,
    init_gpt_weights,
)


class TrajectoryEncoder(nn.Module):
    """BERT-like f_phi: a segment's (state[, action], timestep) tokens -> one embedding z."""

    def __init__(self, obs_dim: int, act_dim: int, config: EncoderConfig):
        super().__init__()
        self.p = config.dropout
        self.use_actions = config.tokens == "state_action"
        self.on_sphere = config.norm_form == "sphere"
        self.token = nn.Linear(obs_dim + (act_dim if self.use_actions else 0), config.hidden_dim)
        self.time = nn.Embedding(config.max_timestep, config.hidden_dim)
        self.blocks = nn.ModuleList(
            TransformerBlock(
                config.hidden_dim, config.n_heads, config.ffn_dim, config.dropout, config.activation, causal=False
            )
            for _ in range(config.n_layers)
        )
        self.ln_final = nn.LayerNorm(config.hidden_dim)
        self.to_z = nn.Linear(config.hidden_dim, config.embedding_dim)

    def forward(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        timesteps: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """``states (n, H, obs)``, ``actions (n, H, act)``, ``timesteps (n, H)`` int64 -> ``z (n, emb)``.

        With ``tokens="states"`` the actions are ignored; with ``norm_form="sphere"`` z is projected
        onto the unit sphere (the norm constraint of Section 4.3 held exactly)."""
        tokens = torch.cat([states, actions], dim=-1) if self.use_actions else states
        x = self.token(tokens) + self.time(timesteps)
        x = dropout(x, self.p, self.training, generator)
        for block in self.blocks:
            x = block(x, generator)
        z = self.to_z(self.ln_final(x).mean(dim=1))
        if self.on_sphere:
            z = z.float()
            z = z / torch.linalg.vector_norm(z, dim=-1, keepdim=True).clamp_min(1e-6)
        return z


class ActionDecoder(nn.Module):
    """GPT-like pi_phi': (z, s_0..s_t) -> a_t with causal attention, tanh output."""

    def __init__(self, obs_dim: int, act_dim: int, config: EncoderConfig):
        super().__init__()
        self.p = config.dropout
        self.z_token = nn.Linear(config.embedding_dim, config.hidden_dim)
        self.state_token = nn.Linear(obs_dim, config.hidden_dim)
        self.time = nn.Embedding(config.max_timestep, config.hidden_dim)
        self.blocks = nn.ModuleList(
            TransformerBlock(
                config.hidden_dim, config.n_heads, config.ffn_dim, config.dropout, config.activation, causal=True
            )
            for _ in range(config.n_layers)
        )
        self.ln_final = nn.LayerNorm(config.hidden_dim)
        self.to_action = nn.Linear(config.hidden_dim, act_dim)

    def forward(
        self,
        z: torch.Tensor,
        states: torch.Tensor,
        timesteps: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """``z (n, emb)``, ``states (n, H, obs)``, ``timesteps (n, H)`` -> predicted actions ``(n, H, act)``."""
        state_tokens = self.state_token(states) + self.time(timesteps)
        x = torch.cat([self.z_token(z).unsqueeze(1), state_tokens], dim=1)
        x = dropout(x, self.p, self.training, generator)
        for block in self.blocks:
            x = block(x, generator)
        return torch.tanh(self.to_action(self.ln_final(x[:, 1:])))


class EncoderDecoder(nn.Module):
    """The BDT pair trained by ``EncoderTrainer``: ``encoder`` (f_phi) and ``decoder`` (pi_phi').

    Parameters are drawn from ``generator`` (GPT-2/BERT init); the global RNG is never touched:
    the modules are built on the meta device, then materialised and initialised explicitly.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: EncoderConfig,
        generator: torch.Generator | None = None,
        device: str | torch.device = "cpu",
    ):
        super().__init__()

        self.obs_dim, self.act_dim = obs_dim, act_dim
        with torch.device("meta"):
            self.encoder = TrajectoryEncoder(obs_dim, act_dim, config)
            self.decoder = ActionDecoder(obs_dim, act_dim, config)
        self.to_empty(device=device)
        if generator is None:
            generator = torch.Generator(device=device).manual_seed(0)
        for module in self.modules():
            init_gpt_weights(module, generator)

    def encode(self, states, actions, timesteps, generator=None) -> torch.Tensor:
        return self.encoder(states, actions, timesteps, generator)

    def decode(self, z, states, timesteps, generator=None) -> torch.Tensor:
        return self.decoder(z, states, timesteps, generator)

