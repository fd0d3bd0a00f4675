"""The visuomotor policy: a causal transformer over precomputed embeddings with a GMM action head.

Per time step the agentview and wrist embeddings, the language embedding and the proprio vector each
go through a small MLP to 64 dims.  Two tokenizations are offered (``PolicyConfig.tokenization``):

- ``"modality"`` (default, LIBERO's BC-Transformer): one token per modality per step, ordered
  (language, agentview, wrist, proprio); a block-causal mask lets every token of step t attend to all
  tokens of steps <= t, and the action is read from the step's language token (LIBERO treats it as
  the action token).  Default because it is the architecture the paper builds on and its
  attention can weigh the modalities separately at every step.
- ``"concat"`` (the paper's wording): the four 64-d embeddings are concatenated into one 256-d token
  per step, with a plain causal mask over steps.

Sinusoidal temporal position encodings are added per step.  Padded steps (before a demo's start)
are hidden from every real token; they only see themselves so that no attention row is empty.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.inputs import proprio_dim as _proprio_dim
from models.inputs import proprio_vector, window_offsets
from pipeline.core.config import PolicyConfig
from pipeline.core.errors import ValidationError
from pipeline.core.modes import Head, Inference, InputNormalization, Tokenization, parse_mode, plain

#: The allowed values of ``PolicyConfig``'s modes (checked when the config is built).
TOKENIZATIONS = Tokenization.values()
INFERENCE_MODES = Inference.values()
HEADS = Head.values()
INPUT_NORMALIZATIONS = InputNormalization.values()
#: The per-step inputs that ``input_normalization="standardize"`` rescales (the language embedding
#: is one unit-norm vector per demo and stays as it is).
NORMALIZED_INPUTS = ("agentview", "eye_in_hand", "proprio")
#: Floor of a standardisation std: constant dimensions (a joint that never moves in the demos)
#: must not blow tiny deployment deviations up into huge inputs.
MIN_INPUT_STD = 1e-3


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))


def sinusoidal_encoding(length: int, dim: int) -> Tensor:
    """(length, dim) sinusoidal position encoding (Vaswani et al.), sin on even, cos on odd dims."""
    position = torch.arange(length, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    pe = torch.zeros(length, dim)
    pe[:, 0::2] = torch.sin(position * div)
    pe[:, 1::2] = torch.cos(position * div)[:, : dim // 2]
    return pe


def attention_mask(n_steps: int, tokens_per_step: int, pad_mask: Tensor | None) -> Tensor:
    """Boolean mask (B or 1, 1, L, L), True = may attend.  Token q sees token k iff
    step(k) <= step(q) and (k is not padding or k is in q's own step)."""
    steps = torch.arange(n_steps * tokens_per_step) // tokens_per_step
    causal = steps[None, :] <= steps[:, None]
    if pad_mask is None:
        return causal[None, None]
    same_step = steps[None, :] == steps[:, None]
    key_pad = pad_mask.repeat_interleave(tokens_per_step, dim=1)  # (B, L)
    return (causal[None] & (~key_pad[:, None, :] | same_step[None]))[:, None]


class SelfAttention(nn.Module):
    def __init__(self, width: int, n_heads: int, head_dim: int, dropout: float) -> None:
        super().__init__()
        self.n_heads, self.head_dim = n_heads, head_dim
        self.qkv = nn.Linear(width, 3 * n_heads * head_dim)
        self.out = nn.Linear(n_heads * head_dim, width)
        self.dropout = dropout

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        b, length, _ = x.shape
        q, k, v = self.qkv(x).view(b, length, 3, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out(y.transpose(1, 2).reshape(b, length, self.n_heads * self.head_dim))


class TransformerBlock(nn.Module):
    """Pre-norm block: x + attn(norm(x)), then x + mlp(norm(x)) (LIBERO's layout)."""

    def __init__(self, width: int, n_heads: int, head_dim: int, mlp_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.attn = SelfAttention(width, n_heads, head_dim, dropout)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, mlp_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(mlp_dim, width)
        )
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        x = x + self.drop(self.attn(self.norm1(x), mask))
        return x + self.drop(self.mlp(self.norm2(x)))


@dataclass
class GMM:
    """A mixture of diagonal Gaussians per (batch, step): means/scales (..., K, A), logits (..., K)."""

    means: Tensor
    scales: Tensor
    logits: Tensor

    def log_prob(self, actions: Tensor) -> Tensor:
        """log p(actions) for actions (..., A) -> (...)."""
        a = actions.unsqueeze(-2)  # (..., 1, A)
        z = (a - self.means) / self.scales
        comp = (-0.5 * z.pow(2) - self.scales.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
        return torch.logsumexp(comp + F.log_softmax(self.logits, dim=-1), dim=-1)

    def mode(self) -> Tensor:
        """Mean of the most likely component, (..., A)."""
        best = self.logits.argmax(-1)[..., None, None]
        best = best.expand(*self.logits.shape[:-1], 1, self.means.shape[-1])
        return self.means.gather(-2, best).squeeze(-2)

    def sample(self, generator: torch.Generator | None = None) -> Tensor:
        probs = F.softmax(self.logits, dim=-1).reshape(-1, self.logits.shape[-1])
        k = torch.multinomial(probs, 1, generator=generator).view(*self.logits.shape[:-1], 1, 1)
        k = k.expand(*self.logits.shape[:-1], 1, self.means.shape[-1])
        mean = self.means.gather(-2, k).squeeze(-2)
        scale = self.scales.gather(-2, k).squeeze(-2)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return mean + scale * noise

    def last_step(self) -> "GMM":
        return GMM(self.means[:, -1], self.scales[:, -1], self.logits[:, -1])


class GMMHead(nn.Module):
    """``gmm_layers`` hidden layers of ``gmm_hidden``; tanh means, softplus + min_std scales, logits."""

    def __init__(self, in_dim: int, cfg: PolicyConfig) -> None:
        super().__init__()
        self.deterministic = cfg.head == "deterministic"
        layers: list[nn.Module] = []
        width = in_dim
        for _ in range(cfg.gmm_layers):
            layers += [nn.Linear(width, cfg.gmm_hidden), nn.ReLU()]
            width = cfg.gmm_hidden
        self.trunk = nn.Sequential(*layers)
        self.modes = 1 if self.deterministic else cfg.gmm_modes
        self.action_dim, self.min_std = cfg.action_dim, cfg.gmm_min_std
        self.means = nn.Linear(width, self.modes * self.action_dim)
        if not self.deterministic:
            self.scales = nn.Linear(width, self.modes * self.action_dim)
            self.logits = nn.Linear(width, self.modes)

    def forward(self, x: Tensor) -> GMM:
        h = self.trunk(x)
        shape = (*x.shape[:-1], self.modes, self.action_dim)
        if self.deterministic:
            means = torch.tanh(self.means(h)).view(shape)
            return GMM(means=means, scales=torch.ones_like(means), logits=means.new_zeros(shape[:-1]))
        return GMM(
            means=torch.tanh(self.means(h)).view(shape),
            scales=(F.softplus(self.scales(h)) + self.min_std).view(shape),
            logits=self.logits(h),
        )


def weighted_nll(log_prob: Tensor, pad_mask: Tensor | None, weights: Tensor | None) -> Tensor:
    """sum(w * -log p) / sum(w) over non-padding frames; w = 1 where no weights are given."""
    w = torch.ones_like(log_prob) if weights is None else weights.to(log_prob.dtype)
    if pad_mask is not None:
        w = w * (~pad_mask).to(log_prob.dtype)
    return -(w * log_prob).sum() / w.sum().clamp_min(1e-12)


class BCTransformerPolicy(nn.Module):
    def __init__(
        self,
        cfg: PolicyConfig,
        agentview_dim: int,
        eye_in_hand_dim: int,
        language_dim: int = 384,
        proprio_dim: int | None = None,
    ) -> None:
        super().__init__()
        # The modes (tokenization, head, input_normalization) were checked when ``cfg`` was built.
        expected_proprio = _proprio_dim(cfg.proprio_keys)
        if proprio_dim is not None and proprio_dim != expected_proprio:
            raise ValidationError(
                f"proprio_dim {proprio_dim} does not match proprio_keys {cfg.proprio_keys} ({expected_proprio})"
            )
        self.cfg = cfg
        self.dims = {
            "agentview_dim": int(agentview_dim),
            "eye_in_hand_dim": int(eye_in_hand_dim),
            "language_dim": int(language_dim),
            "proprio_dim": expected_proprio,
        }
        h = cfg.input_mlp_hidden
        self.language_mlp = mlp(language_dim, h, cfg.language_embed_dim)
        self.agentview_mlp = mlp(agentview_dim, h, cfg.image_embed_dim)
        self.eye_in_hand_mlp = mlp(eye_in_hand_dim, h, cfg.image_embed_dim)
        self.proprio_mlp = mlp(expected_proprio, h, cfg.proprio_embed_dim)
        embeds = [cfg.language_embed_dim, cfg.image_embed_dim, cfg.image_embed_dim, cfg.proprio_embed_dim]
        if cfg.tokenization == "modality":
            if len(set(embeds)) != 1:
                raise ValidationError(f"modality tokenization needs equal embed dims, got {embeds}")
            self.width, self.tokens_per_step = embeds[0], 4
        else:
            self.width, self.tokens_per_step = sum(embeds), 1
        self.register_buffer("position", sinusoidal_encoding(cfg.history, self.width), persistent=False)
        self.blocks = nn.ModuleList(
            TransformerBlock(self.width, cfg.n_heads, cfg.head_dim, cfg.mlp_dim, cfg.dropout)
            for _ in range(cfg.n_layers)
        )
        self.norm = nn.LayerNorm(self.width)
        self.head = GMMHead(self.width, cfg)
        if cfg.input_normalization == "standardize":
            # Identity until fit_input_normalization; buffers, so state_dict (and every checkpoint)
            # carries them and load_state_dict refuses a checkpoint without them.
            for name, dim in zip(NORMALIZED_INPUTS, (agentview_dim, eye_in_hand_dim, expected_proprio)):
                self.register_buffer(f"{name}_mean", torch.zeros(int(dim)))
                self.register_buffer(f"{name}_std", torch.ones(int(dim)))

    def fit_input_normalization(self, inputs: dict[str, Tensor]) -> None:
        """Set the standardisation of ``NORMALIZED_INPUTS`` from ``inputs`` (name -> (N, D) frames).
        A no-op for ``input_normalization="none"``."""
        if self.cfg.input_normalization == "none":
            return
        for name in NORMALIZED_INPUTS:
            values = inputs[name].to(torch.float32)
            mean = getattr(self, f"{name}_mean")
            if values.ndim != 2 or values.shape[1] != mean.shape[0] or values.shape[0] < 2:
                raise ValidationError(f"cannot fit the {name} normalization from shape {tuple(values.shape)}")
            mean.copy_(values.mean(0))
            getattr(self, f"{name}_std").copy_(values.std(0).clamp_min(MIN_INPUT_STD))

    def _input(self, batch: dict[str, Tensor], name: str) -> Tensor:
        x = batch[name]
        if self.cfg.input_normalization == "none":
            return x
        return (x - getattr(self, f"{name}_mean")) / getattr(self, f"{name}_std")

    def architecture(self) -> dict[str, Any]:
        """What a checkpoint must match to load into this policy (plain data: modes as strings)."""
        return {"class": type(self).__name__, "policy": plain(dict(vars(self.cfg))), **self.dims}

    def forward(self, batch: dict[str, Tensor]) -> GMM:
        av, wr, pr = (self._input(batch, name) for name in NORMALIZED_INPUTS)
        b, t = av.shape[:2]
        if t > self.cfg.history:
            raise ValidationError(f"window of {t} steps is longer than history {self.cfg.history}")
        lang = self.language_mlp(batch["language"])[:, None].expand(b, t, -1)
        parts = [lang, self.agentview_mlp(av), self.eye_in_hand_mlp(wr), self.proprio_mlp(pr)]
        pos = self.position[:t]
        if self.tokens_per_step == 1:
            x = torch.cat(parts, dim=-1) + pos
        else:
            x = (torch.stack(parts, dim=2) + pos[:, None]).reshape(b, t * self.tokens_per_step, self.width)
        mask = attention_mask(t, self.tokens_per_step, batch.get("pad_mask"))
        for block in self.blocks:
            x = block(x, mask)
        x = self.norm(x)
        if self.tokens_per_step > 1:
            x = x.view(b, t, self.tokens_per_step, self.width)[:, :, 0]  # the language/action token
        return self.head(x)

    def loss(self, batch: dict[str, Tensor], weights: Tensor | None = None) -> Tensor:
        """Weighted NLL of the batch's actions; ``weights`` (B, T) overrides ``batch["weights"]``."""
        gmm = self(batch)
        w = weights if weights is not None else batch.get("weights")
        return weighted_nll(gmm.log_prob(batch["actions"]), batch.get("pad_mask"), w)


class PolicyRunner:
    """Closed-loop inference: keeps the last ``history`` steps' inputs and acts at the newest one."""

    def __init__(
        self,
        policy: BCTransformerPolicy,
        language_emb: np.ndarray,
        history: int | None = None,
        inference: str | None = None,
        rng: np.random.Generator | int | None = None,
    ) -> None:
        self.policy = policy
        self.history = int(history or policy.cfg.history)
        self.inference = parse_mode(Inference, inference or policy.cfg.inference, "inference")
        language = np.asarray(language_emb, dtype=np.float32).reshape(-1)
        if language.shape[0] != policy.dims["language_dim"]:
            raise ValidationError(
                f"language embedding has {language.shape[0]} dims, policy expects {policy.dims['language_dim']}"
            )
        self.language = torch.from_numpy(language)[None]
        rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        self.steps: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=self.history)

    def reset(self) -> None:
        self.steps.clear()

    def act(
        self,
        agentview_emb: np.ndarray,
        eye_in_hand_emb: np.ndarray,
        joint_states: np.ndarray,
        gripper_states: np.ndarray,
        ee_pos: np.ndarray | None = None,
        ee_ori: np.ndarray | None = None,
    ) -> np.ndarray:
        fields = {"joint_states": joint_states, "gripper_states": gripper_states, "ee_pos": ee_pos, "ee_ori": ee_ori}
        self.steps.append(
            (
                np.asarray(agentview_emb, dtype=np.float32).reshape(-1),
                np.asarray(eye_in_hand_emb, dtype=np.float32).reshape(-1),
                proprio_vector(fields, self.policy.cfg.proprio_keys),
            )
        )
        offsets, pad = window_offsets(np.array([len(self.steps) - 1]), self.history)
        rows = len(self.steps) - 1 + offsets[0]
        av, wr, pr = (torch.from_numpy(np.stack([self.steps[r][i] for r in rows]))[None] for i in range(3))
        batch = {"agentview": av, "eye_in_hand": wr, "proprio": pr, "language": self.language,
                 "pad_mask": torch.from_numpy(pad)}
        # eval() and train() walk every submodule (0.86 ms of a 5.1 ms step, benchmarks/policy_step.py),
        # so a policy that is already in eval mode, as rollouts load it, is left alone
        was_training = self.policy.training
        if was_training:
            self.policy.eval()
        try:
            with torch.inference_mode():
                gmm = self.policy(batch).last_step()
                action = gmm.mode() if self.inference == "mode" else gmm.sample(self.generator)
        finally:
            if was_training:
                self.policy.train()
        return action[0].numpy().astype(np.float64)
