"""Every setting of a run, in one torch-free module, and the named profiles (``paper``, ``fast``, ``smoke``).

Each part of a method has one config dataclass; every field carries a one-line doc (shown by
``clarify train --help``, which ``tyro`` builds from these classes) and the paper's value as its
default (Algorithm 1, Tables 7-10). Every config validates itself in ``__post_init__`` (so a config
that exists is valid: built by hand, by ``tyro``, by ``dataclasses.replace`` or from
``config.json``), raising ``ClarifyError`` with a one-line message. Checks that need several
parts at once (a selector that needs an encoder, a budget smaller than one round) live in
``methods.build_parts``, which runs before anything is written.

Profiles are named overrides of the paper's config (``PROFILES``), applied by ``resolve``.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import tyro

from clarify.errors import ClarifyError

SEED_LIMIT = 2**32
"""Seeds are 32-bit unsigned integers (numpy's SeedSequence accepts more, but torch and the envs do not)."""

ScriptedSource = Literal["scripted", "coherent", "subskill", "wrong-goal"]
SCRIPTED_SOURCES: tuple[str, ...] = typing.get_args(ScriptedSource)
"""The Metaworld dataset sources of ``clarify.data.scripted`` (named here, torch- and env-free, for the CLI and
sweeps): the expert spoiled by zero-mean noise, by coherent failures, or by those stopping after a sub-skill
(docs/datasets.md)."""


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ClarifyError(message)


def _positive(section: str, **values: float) -> None:
    for name, value in values.items():
        _require(value >= 1, f"{section}.{name} must be >= 1, got {value}")


@dataclass
class TeacherConfig:
    """Scripted teacher (Section 5.1) plus the B-Pref noise family; every noise model is off by default."""

    # The alias is spelt with the delimiter `clarify train` parses with (cli.py: use_underscores): tyro
    # converts every flag typed to that delimiter before looking it up, but stores aliases as written, so
    # an alias "--skip-rate" could never be matched. "--skip-rate V" and "--skip-rate=V" reach this one.
    skip_rate: Annotated[float, tyro.conf.arg(aliases=("--skip_rate",))] = 0.5
    """epsilon: no_cop when skip_rule's test against epsilon*H*r_avg holds (gap: |R0 - R1| below it, Section 5.1)."""
    skip_rule: Literal["gap", "bpref"] = "gap"
    """gap: the CLARIFY paper's skip, |R0 - R1| < epsilon*H*r_avg; bpref: B-Pref's skip, max(R0, R1) <= epsilon*H*r_avg
    (neither segment shows progress; B-Pref drops those queries, here they are no_cop)."""
    rationality: float | None = None
    """Boltzmann beta: P(second) = sigmoid(beta * (R1 - R0)); None = always the better segment."""
    myopic_discount: float = 1.0
    """gamma: weight reward t steps before the segment's end by gamma**t when comparing."""
    mistake_prob: float = 0.0
    """Probability of flipping a clear answer."""
    equal_threshold: float = 0.0
    """Answer "equal" (label 3) when |R0 - R1| < equal_threshold * H * r_avg and the query was not skipped;
    with skip_rule gap, equal_threshold <= skip_rate never gives an equal answer (those are skipped first)."""

    def __post_init__(self) -> None:
        _require(
            math.isfinite(self.skip_rate) and self.skip_rate >= 0,
            f"teacher.skip_rate must be a finite number >= 0, got {self.skip_rate}",
        )
        _require(
            self.rationality is None or (math.isfinite(self.rationality) and self.rationality > 0),
            f"teacher.rationality must be > 0, got {self.rationality}",
        )
        _require(
            0.0 < self.myopic_discount <= 1.0, f"teacher.myopic_discount must be in (0, 1], got {self.myopic_discount}"
        )
        _require(0.0 <= self.mistake_prob <= 1.0, f"teacher.mistake_prob must be in [0, 1], got {self.mistake_prob}")
        _require(
            math.isfinite(self.equal_threshold) and self.equal_threshold >= 0,
            f"teacher.equal_threshold must be >= 0, got {self.equal_threshold}",
        )
        _require(
            self.skip_rule in ("gap", "bpref"), f"teacher.skip_rule must be 'gap' or 'bpref', got {self.skip_rule!r}"
        )


@dataclass
class RewardConfig:
    """Markovian MLP reward ensemble; defaults are the paper's Table 9."""

    members: int = 3
    """Number of ensemble members."""
    hidden_dim: int = 256
    """Width of each hidden layer."""
    hidden_layers: int = 3
    """Number of hidden layers; the output layer has a tanh."""
    activation: Literal["relu", "leaky_relu"] = "relu"
    """Hidden-layer activation: relu (Table 9) or leaky_relu (slope 0.01; LiRE's code)."""
    lr: float = 3e-4
    """Adam learning rate."""
    lr_decay: float = 1.0
    """Multiply the lr by this every lr_decay_epochs epochs of one training (1: constant, Table 9; LiRE: 0.9)."""
    lr_decay_epochs: int = 10
    """lr_decay's period in passes over the labelled queries, counted from each training's start (LiRE: 10)."""
    train_rounds: Literal["every", "last"] = "every"
    """Train after every round (Algorithm 1) or once, from its init, after the last on every label (LiRE's code)."""
    batch_size: int = 128
    """Labelled queries per gradient step (each member draws its own shuffle)."""
    epochs: int = 50
    """n_reward as passes over the labelled queries each round (schedule epochs; the cap for early_stop)."""
    schedule: Literal["steps", "epochs", "early_stop"] = "epochs"
    """n_reward's unit: steps (Algorithm 1), epochs, or early_stop (the authors' code: <= epochs, stop at accuracy)."""
    steps: int = 50
    """n_reward as gradient steps each round (schedule steps; Algorithm 1, Table 9)."""
    early_stop_accuracy: float = 0.97
    """schedule early_stop: stop a round's training once train accuracy on strict labels reaches this."""
    loss: Literal["bt", "linear_bt"] = "bt"
    """Preference model: Bradley-Terry on segment returns (Eq. 2) or LiRE's linear BT (S + H over the sum)."""
    relabel_batch: int = 65536
    """Transitions per forward pass when relabelling the dataset."""

    def __post_init__(self) -> None:
        _positive(
            "reward",
            members=self.members,
            hidden_dim=self.hidden_dim,
            hidden_layers=self.hidden_layers,
            batch_size=self.batch_size,
            relabel_batch=self.relabel_batch,
            lr_decay_epochs=self.lr_decay_epochs,
        )
        _require(self.activation in ("relu", "leaky_relu"),
                 f"reward.activation must be relu or leaky_relu, got {self.activation!r}")
        _require(math.isfinite(self.lr_decay) and 0 < self.lr_decay <= 1,
                 f"reward.lr_decay must be in (0, 1], got {self.lr_decay}")
        _require(self.train_rounds in ("every", "last"),
                 f"reward.train_rounds must be every or last, got {self.train_rounds!r}")
        _require(self.epochs >= 0, f"reward.epochs must be >= 0, got {self.epochs}")
        _require(self.steps >= 0, f"reward.steps must be >= 0, got {self.steps}")
        _require(
            self.schedule in ("steps", "epochs", "early_stop"),
            f"reward.schedule must be steps, epochs or early_stop, got {self.schedule!r}",
        )
        _require(
            0.0 < self.early_stop_accuracy <= 1.0,
            f"reward.early_stop_accuracy must be in (0, 1], got {self.early_stop_accuracy}",
        )
        _require(self.loss in ("bt", "linear_bt"), f"reward.loss must be bt or linear_bt, got {self.loss!r}")
        _require(math.isfinite(self.lr) and self.lr > 0, f"reward.lr must be > 0, got {self.lr}")


NormForm = Literal["squared", "max", "sphere"]


@dataclass
class EncoderConfig:
    """CLARIFY's trajectory encoder and its training; defaults are the paper's Table 10 (CLARIFY row) unless noted."""

    embedding_dim: int = 16
    """Dimension of the segment embedding z."""
    hidden_dim: int = 128
    """Transformer width (HIM's BDT value; the paper does not list it)."""
    n_layers: int = 4
    """Transformer blocks in the encoder, and again in the decoder."""
    n_heads: int = 4
    """Attention heads per block."""
    ffn_multiplier: int = 4
    """Feed-forward width as a multiple of ``hidden_dim`` (GPT-2/BERT's 4)."""
    segment_length: tyro.conf.Suppress[int] = 50
    """Context length H: always the run's segment_length (set by ``resolve``)."""
    max_timestep: int = 1000
    """Size of the learned timestep table; episodes longer than this are rejected."""
    dropout: float = 0.1
    """Dropout on token embeddings, attention probabilities and residual branches."""
    activation: Literal["relu", "gelu"] = "relu"
    """Feed-forward activation: relu (paper) or gelu."""
    lr: float = 1e-4
    """AdamW learning rate (not in CLARIFY's table: HIM's and OPPO's value, Table 10's OPPO row)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    grad_clip: float = 0.25
    """Max global gradient norm."""
    batch_size: int = 256
    """Labelled queries per step (both segments embedded; drawn with replacement from D_p)."""
    recon_batch_size: int = 256
    """Random dataset segments per step for L_recon and L_norm (tau ~ D in Eq. recon)."""
    lambda_amb: float = 0.1
    """Weight of L_amb (Eq. loss_dist)."""
    lambda_quad: float = 1.0
    """Weight of L_quad (Eq. loss_quad)."""
    lambda_norm: float = 0.1
    """Weight of L_norm."""
    use_amb_loss: bool = True
    """Ablation switch for L_amb (paper Table 6)."""
    use_quad_loss: bool = True
    """Ablation switch for L_quad (paper Table 6)."""
    n_init_steps: int = 20000
    """n_init: encoder steps after the first (random) query batch."""
    n_emb_steps: int = 2000
    """n_emb: encoder steps after every later round."""
    state_norm_eps: float = 1e-3
    """Added to the dataset state std before dividing (as in the reference IQL)."""
    bf16: Literal["off", "on", "auto"] = "off"
    """CPU bf16 autocast for matmuls: off, on, or auto (on CPUs with AMX-BF16 or AVX512-BF16); ignored on CUDA."""
    norm_form: NormForm = "sphere"
    """||z|| near 1 (Sec. 4.3): sphere (z/||z||; docs/fidelity.md), squared ((||z||-1)^2), max (paper's literal)."""
    tokens: Literal["state_action", "states"] = "state_action"
    """Encoder tokens: (s, a) pairs, or states only (HIM's BDT; z then cannot copy the actions it must decode)."""
    lr_warmup_steps: int = 0
    """Linear learning-rate warm-up over this many encoder steps (the authors' code: 10,000); 0 = none."""

    @property
    def ffn_dim(self) -> int:
        return self.ffn_multiplier * self.hidden_dim

    def __post_init__(self) -> None:
        _positive(
            "encoder",
            embedding_dim=self.embedding_dim,
            hidden_dim=self.hidden_dim,
            n_layers=self.n_layers,
            n_heads=self.n_heads,
            ffn_multiplier=self.ffn_multiplier,
            segment_length=self.segment_length,
            max_timestep=self.max_timestep,
            batch_size=self.batch_size,
            recon_batch_size=self.recon_batch_size,
        )
        _require(
            self.hidden_dim % self.n_heads == 0,
            f"encoder.hidden_dim {self.hidden_dim} is not divisible by encoder.n_heads {self.n_heads}",
        )
        _require(0.0 <= self.dropout < 1.0, f"encoder.dropout must be in [0, 1), got {self.dropout}")
        _require(self.lr > 0 and self.grad_clip > 0, "encoder.lr and encoder.grad_clip must be > 0")
        _require(self.n_init_steps >= 0 and self.n_emb_steps >= 0, "encoder.n_init_steps and n_emb_steps must be >= 0")
        _require(
            self.activation in ("relu", "gelu"), f"encoder.activation must be relu or gelu, got {self.activation!r}"
        )
        _require(self.bf16 in ("off", "on", "auto"), f"encoder.bf16 must be off, on or auto, got {self.bf16!r}")
        _require(
            self.norm_form in typing.get_args(NormForm),
            f"encoder.norm_form must be one of {', '.join(typing.get_args(NormForm))}, got {self.norm_form!r}",
        )
        _require(
            self.tokens in ("state_action", "states"),
            f"encoder.tokens must be state_action or states, got {self.tokens!r}",
        )
        _require(self.lr_warmup_steps >= 0, f"encoder.lr_warmup_steps must be >= 0, got {self.lr_warmup_steps}")


SelectorName = Literal["", "uniform", "disagreement", "rejection", "density"]


@dataclass
class SelectionConfig:
    """Query selection (Section 4.3)."""

    selector: SelectorName = ""
    """Override the method's selector: uniform, disagreement, rejection, density ("" = the method's own)."""
    candidates_per_query: int = 10
    """Candidate pool size as a multiple of the query batch M (pool = M x this; the authors' large_batch = 10)."""
    n_bins: int = 32
    """n_bin: histogram bins over embedding distance for CLARIFY's rejection sampling (Section 4.3)."""
    after_accept: Literal["disagreement", "random", "weighted"] = "random"
    """CLARIFY: which M of the accepted to ask: a random M (docs/clarity.md), the largest disagreement (paper),
    or weighted: the M of the whole pool with the largest disagreement x rho_clr(d), the chance of an answer."""
    density_range: Literal["robust", "max"] = "robust"
    """Histogram span: robust = [0, 99th percentile] with the tail in the last bin; max = [0, max distance]."""

    def __post_init__(self) -> None:
        _positive("selection", candidates_per_query=self.candidates_per_query, n_bins=self.n_bins)
        _require(
            self.after_accept in ("disagreement", "random", "weighted"),
            f"selection.after_accept must be disagreement, random or weighted, got {self.after_accept!r}",
        )
        _require(
            self.density_range in ("robust", "max"),
            f"selection.density_range must be robust or max, got {self.density_range!r}",
        )
        _require(
            self.selector in typing.get_args(SelectorName),
            f"selection.selector must be one of {', '.join(s for s in typing.get_args(SelectorName) if s)}, "
            f"got {self.selector!r}",
        )


@dataclass
class IQLConfig:
    """IQL hyperparameters; defaults are the paper's / CORL's values."""

    hidden_dim: int = 256
    """Width of every hidden layer (actor, critics, value)."""
    n_hidden: int = 2
    """Number of hidden ReLU layers in every network."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor (decayed by a cosine schedule, see actor_lr_schedule)."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin Q networks."""
    value_lr: float = 3e-4
    """Adam learning rate of the value network."""
    actor_lr_schedule: Literal["cosine", "constant"] = "cosine"
    """CORL decays the actor's learning rate to 0 over num_updates with a cosine schedule."""
    batch_size: int = 256
    """Transitions per update (the same batch for all three losses)."""
    discount: float = 0.99
    """Discount factor gamma."""
    beta: float = 3.0
    """AWR inverse temperature: small -> behaviour cloning, large -> greedy w.r.t. Q."""
    expectile: float = 0.7
    """Expectile tau of the value regression (0.5 would be a mean)."""
    target_update_rate: float = 0.005
    """Polyak rate of the target critics after every update."""
    num_updates: int = 200_000
    """Gradient updates in total."""
    exp_adv_max: float = 100.0
    """Clamp of the advantage weights exp(beta * A)."""
    actor: Literal["gaussian", "deterministic"] = "gaussian"
    """CORL's GaussianPolicy (tanh mean, state-independent log std; the mean acts) or its DeterministicPolicy."""
    normalize_states: bool = True
    """Normalise states by the dataset mean and std."""
    state_norm_eps: float = 1e-3
    """Added to the per-dimension std before dividing."""
    eval_every: int = 5_000
    """Evaluate the policy every this many updates (and after the last one)."""
    eval_episodes: int = 20
    """Episodes per evaluation."""
    log_every: int = 1_000
    """Record the three losses every this many updates."""
    compile: Literal["auto", "always", "never"] = "auto"
    """torch.compile the fast path's loss gradients (torch.func); auto compiles for runs of >= 10,000 updates."""
    matmul_precision: Literal["auto", "float32", "bfloat16"] = "float32"
    """Hidden-layer matmul precision: float32 (paper), or auto = bf16 only on a CPU with native bf16 dot products."""

    def __post_init__(self) -> None:
        _positive(
            "iql",
            hidden_dim=self.hidden_dim,
            n_hidden=self.n_hidden,
            batch_size=self.batch_size,
            eval_every=self.eval_every,
            eval_episodes=self.eval_episodes,
            log_every=self.log_every,
        )
        _require(self.num_updates >= 0, f"iql.num_updates must be >= 0, got {self.num_updates}")
        _require(0.0 < self.expectile < 1.0, f"iql.expectile must lie in (0, 1), got {self.expectile}")
        _require(0.0 <= self.discount <= 1.0, f"iql.discount must lie in [0, 1], got {self.discount}")
        _require(
            0.0 < self.target_update_rate <= 1.0,
            f"iql.target_update_rate must lie in (0, 1], got {self.target_update_rate}",
        )
        _require(min(self.actor_lr, self.critic_lr, self.value_lr) > 0, "iql learning rates must be > 0")
        for name, choices in (
            ("actor", ("gaussian", "deterministic")),
            ("compile", ("auto", "always", "never")),
            ("matmul_precision", ("auto", "float32", "bfloat16")),
            ("actor_lr_schedule", ("cosine", "constant")),
        ):
            _require(
                getattr(self, name) in choices,
                f"iql.{name} must be one of {', '.join(choices)}, got {getattr(self, name)!r}",
            )


@dataclass
class PTConfig:
    """Preference Transformer settings; defaults are the CLARIFY paper's appendix table (PT row) where it
    gives one, otherwise the PT paper's README command (BASELINES.md 1.5)."""

    embed_dim: int = 256
    """Transformer width D (paper table: embedding dimension 256)."""
    n_layers: int = 1
    """Causal transformer blocks (paper table: 1)."""
    n_heads: int = 4
    """Attention heads per block (paper table: 4)."""
    ffn_multiplier: int = 4
    """Feed-forward width as a multiple of embed_dim (GPT-2's 4)."""
    attention_dim: int = 256
    """Query/key width of the preference-attention layer (PT: 256)."""
    dropout: float = 0.1
    """Dropout on token embeddings, attention probabilities and residual branches (paper table: 0.1)."""
    activation: Literal["relu", "gelu"] = "relu"
    """Feed-forward activation (PT overrides GPT-2's GELU with ReLU; BASELINES.md pitfall 6)."""
    lr: float = 3e-4
    """AdamW learning rate, constant (PT's warmup-cosine ran between 1e-4 and a 1e-3 peak; pitfall 9)."""
    lr_schedule: Literal["constant", "warmup_cosine"] = "constant"
    """constant lr, or PT's code: lr -> lr x lr_peak_multiplier over lr_warmup_fraction of a training, cosine back."""
    lr_warmup_fraction: float = 0.1
    """warmup_cosine: the share of one training's steps spent warming up linearly (PT: 0.1)."""
    lr_peak_multiplier: float = 10.0
    """warmup_cosine: the peak learning rate as a multiple of lr (PT: 10, i.e. 1e-3 from 1e-4)."""
    train_rounds: Literal["every", "last"] = "every"
    """Train after every round, or once after the last on every label (PT's code; with epochs 10000 its length)."""
    weight_decay: float = 1e-4
    """AdamW weight decay (PT: 1e-4)."""
    batch_size: int = 256
    """Labelled queries per gradient step (PT: 256)."""
    epochs: int = 50
    """Passes over every usable label after each round (as n_reward of the MLP ensemble, Table 9). At M = 50
    labels per round this is 50 steps after round 1 and 200 after round 20 (1000 labels, batch 256)."""
    max_segment_length: int = 1000
    """Size of the timestep table (timesteps count from a segment's start); longer segments are rejected."""
    state_norm_eps: float = 1e-3
    """Added to the dataset state std before dividing."""
    relabel_batch: int = 1024
    """Windows per forward pass when relabelling (memory only; results do not depend on it)."""
    bf16: Literal["off", "on", "auto"] = "off"
    """CPU bf16 autocast for matmuls: "off", "on", or "auto" (on CPUs with AMX-BF16 or AVX512-BF16). Weights,
    optimizer, losses and the residual stream stay fp32; predictions and relabelling always run in fp32."""

    def __post_init__(self) -> None:
        for name in (
            "embed_dim",
            "n_layers",
            "n_heads",
            "ffn_multiplier",
            "attention_dim",
            "batch_size",
            "max_segment_length",
            "relabel_batch",
        ):
            if getattr(self, name) < 1:
                raise ClarifyError(f"pt.{name} must be >= 1, got {getattr(self, name)}")
        if self.embed_dim % self.n_heads:
            raise ClarifyError(f"pt.embed_dim {self.embed_dim} is not divisible by pt.n_heads {self.n_heads}")
        if not 0.0 <= self.dropout < 1.0:
            raise ClarifyError(f"pt.dropout must be in [0, 1), got {self.dropout}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ClarifyError(f"pt.lr must be > 0, got {self.lr}")
        if not self.weight_decay >= 0:
            raise ClarifyError(f"pt.weight_decay must be >= 0, got {self.weight_decay}")
        if self.epochs < 0:
            raise ClarifyError(f"pt.epochs must be >= 0, got {self.epochs}")
        if self.lr_schedule not in ("constant", "warmup_cosine"):
            raise ClarifyError(f"pt.lr_schedule must be constant or warmup_cosine, got {self.lr_schedule!r}")
        if not 0.0 <= self.lr_warmup_fraction < 1.0:
            raise ClarifyError(f"pt.lr_warmup_fraction must be in [0, 1), got {self.lr_warmup_fraction}")
        if not (math.isfinite(self.lr_peak_multiplier) and self.lr_peak_multiplier >= 1.0):
            raise ClarifyError(f"pt.lr_peak_multiplier must be >= 1, got {self.lr_peak_multiplier}")
        if self.train_rounds not in ("every", "last"):
            raise ClarifyError(f"pt.train_rounds must be every or last, got {self.train_rounds!r}")
        if self.activation not in ("relu", "gelu"):
            raise ClarifyError(f"pt.activation must be 'relu' or 'gelu', got {self.activation!r}")
        if self.bf16 not in ("off", "on", "auto"):
            raise ClarifyError(f"pt.bf16 must be 'off', 'on' or 'auto', got {self.bf16!r}")
        if not self.state_norm_eps > 0:
            raise ClarifyError(f"pt.state_norm_eps must be > 0, got {self.state_norm_eps}")


@dataclass
class OPPOConfig:
    """OPPO settings; defaults are the CLARIFY paper's appendix table (OPPO row) where it gives one,
    otherwise OPPO's code (BASELINES.md 2.2-2.5)."""

    embedding_dim: int = 16
    """Dimension of z and z* (paper table: embedding dimension 16; OPPO's human-label variant)."""
    hidden_dim: int = 128
    """Transformer width of encoder and policy (OPPO's code: 128; the paper's table does not list it)."""
    n_layers: int = 4
    """Blocks in the encoder, and again in the policy (paper table: 4)."""
    n_heads: int = 4
    """Attention heads per block (paper table: 4)."""
    ffn_multiplier: int = 4
    """Feed-forward width as a multiple of hidden_dim (OPPO's 512 = 4 x 128)."""
    context_length: tyro.conf.Suppress[int] = 50
    """K: steps of a reconstruction segment and of the policy's context at evaluation (paper table: 50);
    always the run's segment_length (set by ``resolve``)."""
    max_timestep: int = 1000
    """Size of the absolute-timestep table; datasets with longer episodes are rejected."""
    dropout: float = 0.1
    """Dropout on token embeddings, attention probabilities and residual branches (paper table: 0.1)."""
    activation: Literal["relu", "gelu"] = "relu"
    """Feed-forward activation (paper table: ReLU)."""
    lr: float = 1e-4
    """AdamW learning rate of encoder and policy (paper table: 1e-4)."""
    z_star_lr: float = 1e-3
    """AdamW learning rate of z* (paper table: 1e-3)."""
    weight_decay: float = 1e-4
    """AdamW weight decay of encoder, policy and z* (paper table: 1e-4; OPPO decays z* too)."""
    grad_clip: float = 0.25
    """Max gradient norm, applied to the encoder and to the policy separately (paper table: 0.25)."""
    warmup_steps: int = 10000
    """Linear warmup of the policy's learning rate over this many updates (OPPO's only schedule)."""
    alpha: float = 0.5
    """Weight of L_pref in the encoder/policy loss (paper table: alpha 0.5; OPPO's pref_loss_ratio)."""
    beta: float = 0.1
    """Weight of L_norm (paper table: beta 0.1; OPPO's phi_norm_loss_ratio)."""
    margin: float = 1.0
    """Triplet loss margin (paper table: 1)."""
    z_star_init_std: float = 1.0
    """z* is initialised N(0, std^2) (OPPO's human-label variant: 1; the scripted one uses 2)."""
    batch_size: int = 256
    """Labelled pairs per update, drawn with replacement from the run's clear answers (paper table: 256)."""
    recon_batch_size: int = 256
    """Random dataset segments of K steps per update for L_rec (as the encoder's recon batch)."""
    num_updates: int = 100000
    """Updates in all (OPPO: 100 iterations x 1000 steps)."""
    eval_every: int = 5000
    """Evaluate (and checkpoint) every this many updates and after the last (the paper's IQL protocol)."""
    state_norm_eps: float = 1e-3
    """Added to the dataset state std before dividing."""
    pooling: Literal["mean", "sum"] = "mean"
    """How the encoder pools its 2K output tokens before projecting to z: mean, or sum (OPPO's BERT; grows with K)."""
    encoder_norm: Literal["pre", "post"] = "pre"
    """Encoder blocks: pre-LN x + Attn(LN(x)), or post-LN LN(x + Attn(x)) and no final LayerNorm (OPPO's BERT)."""
    bf16: Literal["off", "on", "auto"] = "off"
    """CPU bf16 autocast for matmuls in training: "off", "on", or "auto" (CPUs with AMX-BF16 or AVX512-BF16).
    Weights, optimizers, losses and the residual stream stay fp32; evaluation runs in fp32."""

    def __post_init__(self) -> None:
        for name in (
            "embedding_dim",
            "hidden_dim",
            "n_layers",
            "n_heads",
            "ffn_multiplier",
            "context_length",
            "max_timestep",
            "batch_size",
            "recon_batch_size",
            "num_updates",
            "eval_every",
        ):
            if getattr(self, name) < 1:
                raise ClarifyError(f"oppo.{name} must be >= 1, got {getattr(self, name)}")
        if self.hidden_dim % self.n_heads:
            raise ClarifyError(f"oppo.hidden_dim {self.hidden_dim} is not divisible by oppo.n_heads {self.n_heads}")
        if not 0.0 <= self.dropout < 1.0:
            raise ClarifyError(f"oppo.dropout must be in [0, 1), got {self.dropout}")
        for name in ("lr", "z_star_lr", "grad_clip"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ClarifyError(f"oppo.{name} must be > 0, got {getattr(self, name)}")
        for name in ("weight_decay", "alpha", "beta", "margin", "z_star_init_std", "warmup_steps"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ClarifyError(f"oppo.{name} must be >= 0, got {getattr(self, name)}")
        if not self.state_norm_eps > 0:
            raise ClarifyError(f"oppo.state_norm_eps must be > 0, got {self.state_norm_eps}")
        if self.activation not in ("relu", "gelu"):
            raise ClarifyError(f"oppo.activation must be 'relu' or 'gelu', got {self.activation!r}")
        if self.bf16 not in ("off", "on", "auto"):
            raise ClarifyError(f"oppo.bf16 must be 'off', 'on' or 'auto', got {self.bf16!r}")
        if self.pooling not in ("mean", "sum"):
            raise ClarifyError(f"oppo.pooling must be 'mean' or 'sum', got {self.pooling!r}")
        if self.encoder_norm not in ("pre", "post"):
            raise ClarifyError(f"oppo.encoder_norm must be 'pre' or 'post', got {self.encoder_norm!r}")


@dataclass
class ListwiseConfig:
    """LiRE's listwise feedback settings; defaults are the CLARIFY paper's (Table 10)."""

    comparisons_per_list: int = 100
    """Q: the comparisons one ranked list may use before a new list starts (Q = 1 is pairwise MR)."""
    use_equal_pairs: bool = False
    """Also train on the pairs inside one group as "equal" (0.5/0.5) targets, as LiRE does."""

    def __post_init__(self) -> None:
        if self.comparisons_per_list < 1:
            raise ClarifyError(f"comparisons per list must be >= 1, got {self.comparisons_per_list}")


@dataclass
class RunConfig:
    """Everything that determines one run."""

    task: str = "dial-turn"
    """Task name (see clarify tasks)."""
    method: str = "clarify"
    """Method name (see the README's method table)."""
    seed: int = 0
    """Seed of every random stream of the run, in [0, 2**32)."""
    feedback: int = 0
    """N_total: total labels, no_cop included (0 = the task's budget from the paper's Table 8)."""
    query_batch: int = 50
    """M: queries per round; the first round is uniform (Algorithm 1)."""
    segment_length: int = 50
    """H: steps per segment."""
    heldout_pairs: int = 1000
    """Held-out pairs the teacher would not skip, for pair_accuracy."""
    heldout_segments: int = 1000
    """Held-out segments for return_spearman."""
    device: Literal["cpu", "cuda"] = "cpu"
    """Torch device for every model: cpu or cuda."""
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    iql: IQLConfig = field(default_factory=IQLConfig)
    pt: PTConfig = field(default_factory=PTConfig)
    listwise: ListwiseConfig = field(default_factory=ListwiseConfig)
    oppo: OPPOConfig = field(default_factory=OPPOConfig)

    def __post_init__(self) -> None:
        _require(0 <= self.seed < SEED_LIMIT, f"seed must be in [0, 2**32), got {self.seed}")
        _require(self.feedback >= 0, f"feedback must be >= 0 (0 = the paper's budget), got {self.feedback}")
        _positive(
            "run",
            query_batch=self.query_batch,
            segment_length=self.segment_length,
            heldout_pairs=self.heldout_pairs,
            heldout_segments=self.heldout_segments,
        )
        _require(self.device in ("cpu", "cuda"), f"device must be cpu or cuda, got {self.device!r}")


# -- which settings each method reads ------------------------------------------------------------

SETTINGS_OF_EVERY_RUN = ("task", "method", "seed", "device")
"""Settings every method reads."""
_ASKING = ("feedback", "query_batch", "segment_length", "teacher")
"""A method that asks queries reads its budget, its rounds, its segments and the teacher's settings."""
_HELDOUT = ("heldout_pairs", "heldout_segments")
"""Held-out pairs and segments: the diagnostics of a learnt reward model (and of CLARIFY's encoder)."""


@dataclass(frozen=True)
class MethodSettings:
    """The settings of a RunConfig that one method of ``clarify.methods.METHODS`` reads, torch-free, so that
    ``clarify sweep`` can refuse an axis no method of its grid reads (tests/test_sweep.py checks this table
    against METHODS' part factories)."""

    reads: tuple[str, ...]
    """Sections ("reward") and single settings ("iql.eval_episodes") read besides SETTINGS_OF_EVERY_RUN."""
    forces: tuple[tuple[str, Any], ...] = ()
    """Settings a part factory replaces by its own value whatever the config says."""

    def reads_setting(self, dotted: str) -> bool:
        """Whether a value of the setting ``dotted`` ("reward.lr") can change this method's run."""
        if dotted in dict(self.forces):
            return False
        return any(dotted == entry or dotted.startswith(f"{entry}.") for entry in (*SETTINGS_OF_EVERY_RUN, *self.reads))

    def why_not(self, dotted: str) -> str:
        """Why :meth:`reads_setting` is False for ``dotted``, as a phrase ("asks no queries")."""
        forced = dict(self.forces)
        if dotted in forced:
            return f"sets {dotted}={forced[dotted]} itself"
        section = dotted.split(".")[0]
        if section in (*_ASKING, *_HELDOUT) and "teacher" not in self.reads:
            return "asks no queries"
        if "." in dotted and not any(entry.startswith(f"{section}.") for entry in self.reads):
            return f"reads no {section}.* setting"
        return f"does not read {dotted}"


METHOD_SETTINGS: dict[str, MethodSettings] = {
    "mr": MethodSettings((*_ASKING, *_HELDOUT, "reward", "selection", "iql")),
    "pt": MethodSettings((*_ASKING, *_HELDOUT, "pt", "selection", "iql")),
    "oprl": MethodSettings((*_ASKING, *_HELDOUT, "reward", "selection", "iql")),
    # LiRE's reward model is the ensemble with its linear Bradley-Terry loss (Table 10: "Linear").
    "lire": MethodSettings((*_ASKING, *_HELDOUT, "reward", "listwise", "iql"), forces=(("reward.loss", "linear_bt"),)),
    # No reward model and no encoder: nothing to check on held-out pairs; the evaluator's episodes are iql's.
    "oppo": MethodSettings((*_ASKING, "selection", "oppo", "iql.eval_episodes")),
    "clarify": MethodSettings((*_ASKING, *_HELDOUT, "reward", "encoder", "selection", "iql")),
    "iql-gt": MethodSettings(("iql",)),
    "iql-zero": MethodSettings(("iql",)),
    "bc": MethodSettings(("iql",), forces=(("iql.beta", 0.0),)),
}
"""Per method, the settings it reads (the README's "Many runs" section says what a sweep does with the rest)."""


# -- what each method is made of -----------------------------------------------------------------


@dataclass(frozen=True)
class MethodInfo:
    """What one method of ``clarify.methods.METHODS`` is made of, torch-free, for the tools that must know it
    without building it (the labelling app; ``sweep`` and ``report`` may); ``methods.build_parts`` builds the
    encoder and checks the budget from it, and tests/test_methods.py checks it against what ``METHODS`` builds."""

    asks_queries: bool
    """Runs label rounds (a feedback protocol asks the teacher); False: no label is ever asked."""
    trains_encoder: bool
    """Trains CLARIFY's trajectory encoder each round."""
    needs_ensemble: bool
    """Its own selector ranks pairs by the disagreement of a reward ensemble (of 2 or more members)."""
    learns_reward_model: bool
    """Trains a reward model on the labels (False: the true reward, a constant, or none at all)."""
    policy_learner: Literal["iql", "oppo"]
    """iql: IQL on the relabelled reward (bc: with beta = 0); oppo: OPPO on the labelled pairs."""


METHOD_INFO: dict[str, MethodInfo] = {
    "mr": MethodInfo(True, False, False, True, "iql"),
    "pt": MethodInfo(True, False, False, True, "iql"),
    "oprl": MethodInfo(True, False, True, True, "iql"),
    "lire": MethodInfo(True, False, False, True, "iql"),
    "oppo": MethodInfo(True, False, False, False, "oppo"),
    "clarify": MethodInfo(True, True, True, True, "iql"),
    "iql-gt": MethodInfo(False, False, False, False, "iql"),
    "iql-zero": MethodInfo(False, False, False, False, "iql"),
    "bc": MethodInfo(False, False, False, False, "iql"),
}
"""Per method, what it is made of (fields: ``MethodInfo``; order: the README's method table)."""


def method_info(name: str) -> MethodInfo:
    """What method ``name`` is made of (``ClarifyError`` for a name that is no method)."""
    if name in METHOD_INFO:
        return METHOD_INFO[name]
    raise ClarifyError(f"unknown method {name!r}; available: {', '.join(METHOD_INFO)}")


# -- profiles ------------------------------------------------------------------------------------

# The ``fast`` profile's labelling: reward, encoder and baselines sized for minutes on a CPU.
_FAST_LABELLING: dict[str, Any] = {
    "feedback": 500,
    # The CPU tables (results/table-cpu, issue 18's sweep) were measured with a 20 x M pool.
    "selection": {"candidates_per_query": 20},
    "reward": {"epochs": 20, "hidden_dim": 128},
    "encoder": {
        "hidden_dim": 64,
        "n_layers": 2,
        "n_heads": 2,
        "batch_size": 64,
        "recon_batch_size": 64,
        "n_init_steps": 400,
        "n_emb_steps": 40,
        "bf16": "auto",
    },
    # PT: ~960 steps a run, 1.5-3 CPU-minutes; OPPO: ~4 CPU-minutes (benchmarks/baselines_throughput.py).
    "pt": {"embed_dim": 64, "attention_dim": 64, "n_heads": 2, "batch_size": 64, "epochs": 20, "bf16": "auto"},
    "oppo": {
        "hidden_dim": 64,
        "n_layers": 2,
        "n_heads": 2,
        "batch_size": 32,
        "recon_batch_size": 32,
        "num_updates": 1000,
        "eval_every": 250,
        "warmup_steps": 100,
        "bf16": "auto",
    },
}

PROFILES: dict[str, dict[str, Any]] = {
    # The paper's values, fp32 everywhere.
    "paper": {},
    # A CPU run of minutes that still shows the methods apart (README has the measured times).
    # Encoder at 1/32 of the paper's per-step work; bf16 matmuls where the CPU has native bf16.
    "fast": {
        **_FAST_LABELLING,
        "iql": {"num_updates": 20000, "eval_every": 5000, "eval_episodes": 10, "matmul_precision": "auto"},
    },
    # fast's labelling with policy learning long enough for success rates to separate beyond
    # seed noise on 2 CPU cores (issue 11's measured table): 50k IQL updates, 20 episodes an evaluation.
    "long": {
        **_FAST_LABELLING,
        "iql": {"num_updates": 50000, "eval_every": 5000, "eval_episodes": 20, "matmul_precision": "auto"},
    },
    # Seconds, for tests.
    "smoke": {
        "feedback": 100,
        "heldout_pairs": 200,
        "heldout_segments": 200,
        "reward": {"epochs": 2, "hidden_dim": 32},
        "encoder": {
            "hidden_dim": 32,
            "n_layers": 1,
            "n_heads": 2,
            "batch_size": 32,
            "recon_batch_size": 32,
            "n_init_steps": 10,
            "n_emb_steps": 5,
        },
        "iql": {"num_updates": 200, "eval_every": 100, "eval_episodes": 2, "hidden_dim": 32, "log_every": 50},
        "pt": {"embed_dim": 32, "attention_dim": 32, "n_heads": 2, "batch_size": 32, "epochs": 2},
        "oppo": {
            "hidden_dim": 32,
            "n_layers": 1,
            "n_heads": 2,
            "batch_size": 32,
            "recon_batch_size": 32,
            "num_updates": 50,
            "eval_every": 25,
            "warmup_steps": 10,
        },
    },
}
ProfileName = Literal["paper", "fast", "long", "smoke"]


def apply_overrides(config: Any, overrides: dict[str, Any], where: str) -> Any:
    """A copy of a (nested) config dataclass with ``overrides`` applied; unknown keys are errors.

    Values are taken as they are (profiles and ``config.json`` hold typed JSON values); each
    config's ``__post_init__`` then validates the result.
    """
    names = {f.name for f in dataclasses.fields(config)}
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            raise ClarifyError(f"{where}: unknown setting {key!r}; known: {', '.join(sorted(names))}")
        current = getattr(config, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ClarifyError(f"{where}.{key}: expected a mapping of settings")
            changes[key] = apply_overrides(current, value, f"{where}.{key}")
        else:
            changes[key] = value
    try:
        return dataclasses.replace(config, **changes)
    except TypeError as exc:  # e.g. a string where a number belongs, from a hand-edited config.json
        raise ClarifyError(f"{where}: {exc}") from None


DERIVED_SETTINGS = {"encoder.segment_length": "segment_length", "oppo.context_length": "segment_length"}
"""Settings that ``with_segment_length`` always sets from another (a value given for them never reaches a run)."""


def with_segment_length(config: RunConfig) -> RunConfig:
    """The encoder's and OPPO's context is the segment: one length, set in one place."""
    return dataclasses.replace(
        config,
        encoder=dataclasses.replace(config.encoder, segment_length=config.segment_length),
        oppo=dataclasses.replace(config.oppo, context_length=config.segment_length),
    )


def resolve(profile: str = "paper", overrides: dict[str, Any] | None = None) -> RunConfig:
    """The paper's config with a profile's overrides, then the caller's, applied in that order."""
    if profile not in PROFILES:
        raise ClarifyError(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}")
    config = apply_overrides(RunConfig(), PROFILES[profile], f"profile {profile}")
    return with_segment_length(apply_overrides(config, overrides or {}, "option"))


def as_dict(config: RunConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def from_dict(payload: dict[str, Any]) -> RunConfig:
    """Rebuild a config from ``config.json`` (keys that are not settings, such as ``profile``, are ignored)."""
    names = {f.name for f in dataclasses.fields(RunConfig)}
    return apply_overrides(RunConfig(), {k: v for k, v in payload.items() if k in names}, "config.json")
