"""Training windows over precomputed embeddings (the store's ``FrameArrays``), built vectorised.

A window is the ``history`` consecutive frames of one demo that end at a given frame.  Windows that
would reach before the demo's first frame are padded at the front: the padded slots point at the
demo's first frame (any real row would do) and are flagged in ``pad_mask`` so that the policy never
attends to them and the loss ignores them.  ``PolicyRunner`` builds its inference window with the
same ``models.inputs.window_offsets`` function, so training and inference pad identically.

Everything is index arithmetic on whole arrays: the dataset keeps one ``(N, D)`` tensor per field and
an ``(N, history)`` row-index array; a batch is a single gather.  No Python loop runs per sample.
"""

from __future__ import annotations

from typing import Any, Mapping, Protocol, Sequence

import numpy as np
import torch
from torch import Tensor

from models.inputs import PROPRIO_FIELD_DIMS, proprio_vector, window_offsets
from pipeline.core.config import DEFAULT_PROPRIO_KEYS
from pipeline.core.errors import ValidationError
from store.types import FrameArrays

Batch = dict[str, Tensor]


class FrameArraysLike(Protocol):
    """The fields of ``store.types.FrameArrays`` this module reads (rows sorted by demo, frame)."""

    demo_id: np.ndarray
    frame_index: np.ndarray
    demo_length: np.ndarray
    agentview: np.ndarray
    eye_in_hand: np.ndarray
    joint_states: np.ndarray
    gripper_states: np.ndarray
    ee_pos: np.ndarray
    ee_ori: np.ndarray
    actions: np.ndarray
    language: Mapping[str, np.ndarray]


def _check_sorted_contiguous(demo_id: np.ndarray, frame_index: np.ndarray) -> None:
    """Rows must be sorted by (demo, frame) with frames 0, 1, 2, ... of each demo contiguous."""
    n = len(demo_id)
    if n == 0:
        raise ValidationError("FrameArrays is empty: no frames to build windows from")
    starts = np.ones(n, dtype=bool)
    starts[1:] = demo_id[1:] != demo_id[:-1]
    expected = np.where(starts, 0, np.r_[0, frame_index[:-1] + 1])
    bad = np.flatnonzero(frame_index != expected)
    if bad.size:
        i = int(bad[0])
        raise ValidationError(
            f"frames of demo {demo_id[i]!r} are not contiguous from 0: row {i} has frame_index "
            f"{int(frame_index[i])}, expected {int(expected[i])} (rows must be sorted by demo_id, frame_index)"
        )
    first_rows = np.flatnonzero(starts)
    if len(np.unique(demo_id[first_rows])) != len(first_rows):
        raise ValidationError("a demo's frames appear in more than one block: rows must be sorted by demo_id")


def _float_tensor(name: str, array: np.ndarray, n: int, dim: int | None = None) -> Tensor:
    array = np.asarray(array)
    if array.ndim != 2 or array.shape[0] != n or (dim is not None and array.shape[1] != dim):
        want = f"({n}, {dim if dim is not None else 'D'})"
        raise ValidationError(f"FrameArrays.{name} has shape {array.shape}, expected {want}")
    out = torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))
    if not torch.isfinite(out).all():
        raise ValidationError(f"FrameArrays.{name} contains NaN or inf")
    return out


def _aug_tensor(name: str, array: np.ndarray | None, n: int, dim: int) -> Tensor | None:
    if array is None:
        return None
    array = np.asarray(array)
    if array.ndim != 3 or array.shape[0] != n or array.shape[2] != dim:
        raise ValidationError(f"FrameArrays.{name} has shape {array.shape}, expected ({n}, n_aug, {dim})")
    if array.shape[1] == 0:
        return None
    out = torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))
    if not torch.isfinite(out).all():
        raise ValidationError(f"FrameArrays.{name} contains NaN or inf")
    return out


def frame_weight_vector(
    demo_id: np.ndarray, frame_index: np.ndarray, demo_length: np.ndarray,
    weights: Mapping[str, np.ndarray] | None,
) -> np.ndarray:
    """Per-row loss weights from ``weights`` (demo id -> ``(T,)``); demos not named get ones."""
    out = np.ones(len(demo_id), dtype=np.float32)
    if not weights:
        return out
    present = set(np.unique(demo_id).tolist())
    unknown = sorted(set(weights) - present)
    if unknown:
        raise ValidationError(f"weights given for demo(s) not in the dataset: {unknown[:5]}")
    for did, w in weights.items():
        rows = np.flatnonzero(demo_id == did)
        length = int(demo_length[rows[0]])
        w = np.asarray(w, dtype=np.float32)
        if w.shape != (length,):
            raise ValidationError(f"weights of demo {did!r} have shape {w.shape}, expected ({length},)")
        if not np.isfinite(w).all() or (w < 0).any():
            raise ValidationError(f"weights of demo {did!r} must be finite and >= 0")
        out[rows] = w[frame_index[rows]]
    return out


class WindowDataset(torch.utils.data.Dataset):
    """Windows of ``history`` frames ending at every frame of the given FrameArrays.

    ``batch(indices)`` returns the training batch dict of DESIGN.md (one gather per field);
    ``__getitem__`` returns one window without the batch axis, for torch's DataLoader.
    """

    @classmethod
    def for_policy(
        cls, frames: FrameArraysLike, policy_cfg: Any, weights: Mapping[str, np.ndarray] | None = None
    ) -> "WindowDataset":
        """Windows shaped for a policy built with ``policy_cfg`` (its ``history`` and
        ``proprio_keys``).  Fine-tuning an existing policy passes the policy's own config, not the
        run's: a checkpoint keeps the proprio it was trained with when the defaults change."""
        return cls(frames, policy_cfg.history, weights=weights, proprio_keys=policy_cfg.proprio_keys)

    def __init__(
        self,
        frames: FrameArraysLike,
        history: int,
        weights: Mapping[str, np.ndarray] | None = None,
        proprio_keys: Sequence[str] = DEFAULT_PROPRIO_KEYS,
    ) -> None:
        demo_id = np.asarray(frames.demo_id).astype(str)
        frame_index = np.asarray(frames.frame_index, dtype=np.int64)
        demo_length = np.asarray(frames.demo_length, dtype=np.int64)
        _check_sorted_contiguous(demo_id, frame_index)
        n = len(demo_id)
        self.history = int(history)
        self.proprio_keys = tuple(proprio_keys)
        self.demo_id = demo_id
        self.frame_index = frame_index
        self.demo_length = demo_length

        self.agentview = _float_tensor("agentview", frames.agentview, n)
        self.eye_in_hand = _float_tensor("eye_in_hand", frames.eye_in_hand, n)
        # Embeddings of augmented images (the store's n_aug variants per frame), sampled per step
        # at training time; None when the store keeps none.
        self.agentview_aug = _aug_tensor("agentview_aug", getattr(frames, "agentview_aug", None), n, self.agentview.shape[1])
        self.eye_in_hand_aug = _aug_tensor(
            "eye_in_hand_aug", getattr(frames, "eye_in_hand_aug", None), n, self.eye_in_hand.shape[1]
        )
        if (self.agentview_aug is None) != (self.eye_in_hand_aug is None) or (
            self.agentview_aug is not None and self.agentview_aug.shape[1] != self.eye_in_hand_aug.shape[1]
        ):
            raise ValidationError("FrameArrays has augmented embeddings for one camera but not the other")
        fields = {k: getattr(frames, k, None) for k in PROPRIO_FIELD_DIMS}
        self.proprio = _float_tensor("proprio", proprio_vector(fields, self.proprio_keys), n)
        self.actions = _float_tensor("actions", frames.actions, n, 7)

        self.demo_names, demo_row = np.unique(demo_id, return_inverse=True)
        missing = [d for d in self.demo_names if d not in frames.language]
        if missing:
            raise ValidationError(f"FrameArrays.language has no embedding for demo(s) {missing[:5]}")
        self.language = _float_tensor(
            "language", np.stack([np.asarray(frames.language[d]) for d in self.demo_names]), len(self.demo_names)
        )
        self.demo_row = torch.from_numpy(demo_row.astype(np.int64))

        offsets, pad = window_offsets(frame_index, self.history)
        self.window_rows = torch.from_numpy(np.arange(n, dtype=np.int64)[:, None] + offsets)
        self.pad_mask = torch.from_numpy(pad)
        self.frame_weights = torch.from_numpy(frame_weight_vector(demo_id, frame_index, demo_length, weights))
        self._frames = frames

    # ---- sizes -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.demo_id)

    @property
    def agentview_dim(self) -> int:
        return int(self.agentview.shape[1])

    @property
    def eye_in_hand_dim(self) -> int:
        return int(self.eye_in_hand.shape[1])

    @property
    def language_dim(self) -> int:
        return int(self.language.shape[1])

    @property
    def proprio_dim(self) -> int:
        return int(self.proprio.shape[1])

    @property
    def demo_ids(self) -> list[str]:
        return [str(d) for d in self.demo_names]

    # ---- batches -----------------------------------------------------------------------------
    @property
    def n_aug(self) -> int:
        return 0 if self.agentview_aug is None else int(self.agentview_aug.shape[1])

    def batch(self, indices: np.ndarray | Sequence[int], rng: np.random.Generator | None = None) -> Batch:
        """The windows ``indices`` as a batch.  With ``rng`` and augmented embeddings in the store,
        each (window, step, camera) independently takes the original or one of the ``n_aug``
        augmented variants, uniformly (training-time augmentation); without ``rng`` the originals."""
        idx = torch.as_tensor(np.asarray(indices, dtype=np.int64))
        rows = self.window_rows[idx]  # (B, T)
        return {
            "agentview": self._camera(self.agentview, self.agentview_aug, rows, rng),
            "eye_in_hand": self._camera(self.eye_in_hand, self.eye_in_hand_aug, rows, rng),
            "proprio": self.proprio[rows],
            "language": self.language[self.demo_row[idx]],
            "actions": self.actions[rows],
            "weights": self.frame_weights[rows],
            "pad_mask": self.pad_mask[idx],
        }

    def _camera(self, original: Tensor, augmented: Tensor | None, rows: Tensor, rng: np.random.Generator | None) -> Tensor:
        out = original[rows]
        if augmented is None or rng is None:
            return out
        variant = torch.from_numpy(rng.integers(0, augmented.shape[1] + 1, size=tuple(rows.shape)))
        use = variant > 0
        out[use] = augmented[rows[use], variant[use] - 1]
        return out

    def __getitem__(self, i: int) -> Batch:
        return {k: v[0] for k, v in self.batch([int(i)]).items()}

    def with_weights(self, weights: Mapping[str, np.ndarray] | None) -> "WindowDataset":
        """The same windows with other per-frame weights (arrays are shared, not copied)."""
        clone = object.__new__(WindowDataset)
        clone.__dict__.update(self.__dict__)
        clone.frame_weights = torch.from_numpy(
            frame_weight_vector(self.demo_id, self.frame_index, self.demo_length, weights)
        )
        return clone


def concat_batches(a: Batch, b: Batch) -> Batch:
    """Rows of ``a`` followed by rows of ``b`` (ER's current + replay batch)."""
    if a.keys() != b.keys():
        raise ValidationError(f"batches have different fields: {sorted(a)} vs {sorted(b)}")
    return {k: torch.cat([a[k], b[k]], dim=0) for k in a}


def epoch_batches(n: int, batch_size: int, rng: np.random.Generator) -> list[np.ndarray]:
    """A shuffled pass over ``n`` windows in batches of ``batch_size`` (the last may be smaller)."""
    order = rng.permutation(n)
    return [order[i : i + batch_size] for i in range(0, n, batch_size)]


def sample_replay_indices(n: int, batch_size: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform sample (with replacement) of ``batch_size`` windows of the memory M."""
    if n <= 0:
        raise ValidationError("cannot sample a replay batch from an empty memory")
    return rng.integers(0, n, size=batch_size)


def synthetic_frame_arrays(
    lengths: Sequence[int],
    rng: np.random.Generator,
    *,
    agentview_dim: int = 32,
    eye_in_hand_dim: int = 32,
    language_dim: int = 384,
    demo_prefix: str = "demo",
):
    """``store.types.FrameArrays`` of random embeddings whose actions are a fixed smooth function of
    them (so a policy can learn them): for tests and benchmarks that need no simulator.

    Actions are ``tanh`` of a random linear map of (agentview, proprio) plus the demo's language,
    so they vary across frames and demos."""
    n = int(sum(lengths))
    demo_id = np.concatenate([[f"{demo_prefix}-{i:03d}"] * length for i, length in enumerate(lengths)]).astype(object)
    frame_index = np.concatenate([np.arange(length) for length in lengths]).astype(np.int64)
    demo_length = np.concatenate([[length] * length for length in lengths]).astype(np.int64)
    agentview = rng.normal(size=(n, agentview_dim)).astype(np.float32)
    eye_in_hand = rng.normal(size=(n, eye_in_hand_dim)).astype(np.float32)
    joint = rng.normal(scale=0.5, size=(n, 7)).astype(np.float32)
    gripper = rng.uniform(0.0, 0.04, size=(n, 2)).astype(np.float32)
    language = {f"{demo_prefix}-{i:03d}": rng.normal(size=language_dim).astype(np.float32) for i in range(len(lengths))}
    lang_rows = np.stack([language[str(d)] for d in demo_id])
    w_img = rng.normal(size=(agentview_dim, 7)) / np.sqrt(agentview_dim)
    w_joint = rng.normal(size=(7, 7)) / np.sqrt(7)
    w_lang = rng.normal(size=(language_dim, 7)) / np.sqrt(language_dim)
    actions = np.tanh(agentview @ w_img + joint @ w_joint + 0.5 * lang_rows @ w_lang).astype(np.float32)
    return FrameArrays(
        demo_id=demo_id, frame_index=frame_index, demo_length=demo_length,
        agentview=agentview, eye_in_hand=eye_in_hand, joint_states=joint, gripper_states=gripper,
        ee_pos=rng.normal(size=(n, 3)).astype(np.float32), ee_ori=rng.normal(size=(n, 3)).astype(np.float32),
        actions=actions, language=language,
    )
