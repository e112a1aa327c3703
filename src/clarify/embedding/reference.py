"""The conventional encoder/decoder: ``nn.MultiheadAttention`` blocks, the oracle of ``EncoderDecoder``.

Given our weights (``copy_weights``), it computes the same function as the fast
``clarify.embedding.encoder.EncoderDecoder``; ``tests/test_encoder.py`` checks that, and
``benchmarks/encoder_throughput.py`` measures both. It is the specification, not a path any run uses.
"""

from __future__ import annotations

import torch
from torch import nn

from clarify.configs import EncoderConfig
from clarify.embedding.encoder import EncoderDecoder


class ConventionalBlock(nn.Module):
    def __init__(self, config: EncoderConfig):
        super().__init__()
        width = config.hidden_dim
        self.ln_attn = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, config.n_heads, dropout=config.dropout, batch_first=True)
        self.drop_attn = nn.Dropout(config.dropout)
        self.ln_ffn = nn.LayerNorm(width)
        self.ffn = nn.Sequential(
            nn.Linear(width, config.ffn_dim),
            nn.ReLU() if config.activation == "relu" else nn.GELU(),
            nn.Linear(config.ffn_dim, width),
        )
        self.drop_ffn = nn.Dropout(config.dropout)

    def forward(self, x, attn_mask=None):
        h = self.ln_attn(x)
        attended, _ = self.attn(h, h, h, attn_mask=attn_mask)
        x = x + self.drop_attn(attended)
        return x + self.drop_ffn(self.ffn(self.ln_ffn(x)))


class ConventionalEncoderDecoder(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, config: EncoderConfig):
        super().__init__()
        width = config.hidden_dim
        self.enc_token = nn.Linear(obs_dim + act_dim, width)
        self.enc_time = nn.Embedding(config.max_timestep, width)
        self.enc_drop = nn.Dropout(config.dropout)
        self.enc_blocks = nn.ModuleList(ConventionalBlock(config) for _ in range(config.n_layers))
        self.enc_ln = nn.LayerNorm(width)
        self.enc_out = nn.Linear(width, config.embedding_dim)
        self.on_sphere = config.norm_form == "sphere"
        self.dec_z = nn.Linear(config.embedding_dim, width)
        self.dec_state = nn.Linear(obs_dim, width)
        self.dec_time = nn.Embedding(config.max_timestep, width)
        self.dec_drop = nn.Dropout(config.dropout)
        self.dec_blocks = nn.ModuleList(ConventionalBlock(config) for _ in range(config.n_layers))
        self.dec_ln = nn.LayerNorm(width)
        self.dec_out = nn.Linear(width, act_dim)
        causal = nn.Transformer.generate_square_subsequent_mask(config.segment_length + 1)
        self.register_buffer("causal_mask", causal, persistent=False)

    def encode(self, states, actions, timesteps):
        x = self.enc_drop(self.enc_token(torch.cat([states, actions], -1)) + self.enc_time(timesteps))
        for block in self.enc_blocks:
            x = block(x)
        z = self.enc_out(self.enc_ln(x).mean(dim=1))
        return nn.functional.normalize(z.float(), dim=-1, eps=1e-6) if self.on_sphere else z

    def decode(self, z, states, timesteps):
        x = torch.cat([self.dec_z(z).unsqueeze(1), self.dec_state(states) + self.dec_time(timesteps)], dim=1)
        x = self.dec_drop(x)
        for block in self.dec_blocks:
            x = block(x, attn_mask=self.causal_mask)
        return torch.tanh(self.dec_out(self.dec_ln(x[:, 1:])))


@torch.no_grad()
def copy_weights(ours: EncoderDecoder, theirs: ConventionalEncoderDecoder) -> None:
    """Give the conventional model exactly our parameters (same layout, renamed)."""

    def block(src, dst):
        dst.ln_attn.load_state_dict(src.ln_attn.state_dict())
        dst.attn.in_proj_weight.copy_(src.qkv.weight)
        dst.attn.in_proj_bias.copy_(src.qkv.bias)
        dst.attn.out_proj.load_state_dict(src.attn_out.state_dict())
        dst.ln_ffn.load_state_dict(src.ln_ffn.state_dict())
        dst.ffn[0].load_state_dict(src.ffn_in.state_dict())
        dst.ffn[2].load_state_dict(src.ffn_out.state_dict())

    enc, dec = ours.encoder, ours.decoder
    theirs.enc_token.load_state_dict(enc.token.state_dict())
    theirs.enc_time.load_state_dict(enc.time.state_dict())
    theirs.enc_ln.load_state_dict(enc.ln_final.state_dict())
    theirs.enc_out.load_state_dict(enc.to_z.state_dict())
    theirs.dec_z.load_state_dict(dec.z_token.state_dict())
    theirs.dec_state.load_state_dict(dec.state_token.state_dict())
    theirs.dec_time.load_state_dict(dec.time.state_dict())
    theirs.dec_ln.load_state_dict(dec.ln_final.state_dict())
    theirs.dec_out.load_state_dict(dec.to_action.state_dict())
    for src, dst in zip(enc.blocks, theirs.enc_blocks):
        block(src, dst)
    for src, dst in zip(dec.blocks, theirs.dec_blocks):
        block(src, dst)
