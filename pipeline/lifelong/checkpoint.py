"""Policy checkpoints: atomic writes, and loads that refuse a different architecture.

A checkpoint is one ``torch.save`` dict (loadable with ``weights_only=True``):
``format``, ``architecture`` (``BCTransformerPolicy.architecture()``: policy config + input dims),
``policy_state``, and whatever the writer adds (run config, algorithm state, optimizer state, RNG
states, memory contents, encoder ids ...).  It is written to a temporary file in the same directory
and renamed, so a killed writer never leaves a truncated checkpoint under the final name.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch

from models.policy import BCTransformerPolicy
from pipeline.core.config import PolicyConfig, TrainConfig
from pipeline.core.errors import CheckpointError
from pipeline.lifelong.algos import ALGORITHMS

FORMAT = "rwla-policy/1"


def _normalise(value: Any) -> Any:
    """JSON round-trip, so tuples and lists (e.g. betas) compare equal after a save."""
    return json.loads(json.dumps(value, sort_keys=True, default=str))


#: PolicyConfig fields whose default changed after they were added: the value a checkpoint that
#: predates the field was made with (such a checkpoint has no input statistics, for instance).
PREDATING_POLICY_VALUES: dict[str, Any] = {"input_normalization": "none"}


def _with_policy_defaults(arch: dict[str, Any]) -> dict[str, Any]:
    """Fill PolicyConfig fields a checkpoint predates with the value it was made with: the
    default, or ``PREDATING_POLICY_VALUES`` where the default changed since."""
    if "policy" not in arch:
        return arch
    defaults = {f.name: getattr(PolicyConfig(), f.name) for f in dataclasses.fields(PolicyConfig)}
    return {**arch, "policy": {**defaults, **PREDATING_POLICY_VALUES, **arch["policy"]}}


def architecture_diff(expected: dict[str, Any], found: dict[str, Any]) -> list[str]:
    """Human-readable differences between two architecture dicts ('' if none)."""
    a, b = _normalise(_with_policy_defaults(expected)), _normalise(_with_policy_defaults(found))
    diffs = []
    flat_a = {**{k: v for k, v in a.items() if k != "policy"}, **{f"policy.{k}": v for k, v in a.get("policy", {}).items()}}
    flat_b = {**{k: v for k, v in b.items() if k != "policy"}, **{f"policy.{k}": v for k, v in b.get("policy", {}).items()}}
    for key in sorted(set(flat_a) | set(flat_b)):
        if flat_a.get(key) != flat_b.get(key):
            diffs.append(f"{key}: expected {flat_a.get(key)!r}, checkpoint has {flat_b.get(key)!r}")
    return diffs


def save_checkpoint(path: str | Path, policy: torch.nn.Module, **extra: Any) -> Path:
    """Write ``policy`` (and ``extra`` entries) to ``path`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "architecture": policy.architecture(), "policy_state": policy.state_dict(), **extra}
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(payload, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw checkpoint dict; CheckpointError if missing, unreadable or not ours."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated/corrupt files
        raise CheckpointError(f"checkpoint {path} is unreadable ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a {FORMAT} checkpoint")
    return payload


def load_policy_state(policy: torch.nn.Module, payload: dict[str, Any], source: str = "checkpoint") -> None:
    """Load the weights of ``payload`` into ``policy``, refusing a different architecture."""
    diffs = architecture_diff(policy.architecture(), payload["architecture"])
    if diffs:
        raise CheckpointError(f"{source} was made by a different architecture/config: " + "; ".join(diffs))
    policy.load_state_dict(payload["policy_state"])


def build_policy(architecture: dict[str, Any]) -> torch.nn.Module:
    if architecture.get("class") != BCTransformerPolicy.__name__:
        raise CheckpointError(f"unknown policy class {architecture.get('class')!r} in checkpoint")
    policy_fields = dict(_with_policy_defaults(architecture)["policy"])
    try:
        cfg = PolicyConfig(**policy_fields)
    except TypeError as exc:
        raise CheckpointError(f"checkpoint policy config does not fit PolicyConfig: {exc}") from exc
    return BCTransformerPolicy(
        cfg,
        agentview_dim=architecture["agentview_dim"],
        eye_in_hand_dim=architecture["eye_in_hand_dim"],
        language_dim=architecture["language_dim"],
        proprio_dim=architecture["proprio_dim"],
    )


def load_policy(
    path: str | Path, *, expected_architecture: dict[str, Any] | None = None, stage: int | None = None
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Rebuild the policy stored at ``path``; returns ``(policy in eval mode, the other entries)``.

    ``expected_architecture``: refuse (CheckpointError) a checkpoint whose architecture differs.
    ``stage``: for algorithms that evaluate with a task's stage (PackNet), the network for that
    stage's tasks; ignored by the others.
    """
    payload = load_checkpoint(path)
    if expected_architecture is not None:
        diffs = architecture_diff(expected_architecture, payload["architecture"])
        if diffs:
            raise CheckpointError(f"checkpoint {path} was made by a different architecture/config: " + "; ".join(diffs))
    policy = build_policy(payload["architecture"])
    load_policy_state(policy, payload, source=f"checkpoint {path}")
    meta = {k: v for k, v in payload.items() if k != "policy_state"}
    if stage is not None and payload.get("algorithm") and payload.get("algorithm_state") is not None:
        algo_cls = ALGORITHMS.get(payload["algorithm"])
        if algo_cls.needs_task_id_at_eval:
            algo = algo_cls(policy, TrainConfig())
            algo.load_state_dict(payload["algorithm_state"])
            policy = algo.policy_for_stage(stage)
    policy.eval()
    return policy, meta


def param_digest(policy: torch.nn.Module) -> str:
    """SHA-256 over every parameter and buffer (name, dtype, shape, bytes): equal iff bit-identical."""
    h = hashlib.sha256()
    for name, tensor in sorted(policy.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())  # raw bytes of any dtype
    return h.hexdigest()
