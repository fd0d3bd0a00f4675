"""Demo descriptions: every demonstration gets its own paraphrase of its task instruction.

The RWLA paper blurs task boundaries by giving each demonstration an LLM paraphrase of its
instruction (Phi-3-mini-4k-instruct), so a description no longer names a task one-to-one.  No LLM
can be downloaded here, so two providers sit behind one interface (``Paraphraser``, registered in
``PARAPHRASERS``):

- ``template`` (default, offline): the instruction grammar of ``pipeline.language.grammar`` parses
  the instruction into a meaning frame and realises it again with synonyms and new sentence frames,
  so the object and the target stay identifiable; instructions it cannot parse keep their words and
  only get new frames.
- ``local-lm``: a causal LM that the user has on disk (``transformers`` ``save_pretrained``
  directory), prompted with the paper's intent (same meaning, varied phrasing).

Every provider returns ``n`` distinct paraphrases, none equal to the instruction, deterministically
per generator.  ``demo_description(instruction, demo_key, seed)`` derives a per-demo generator from
(seed, instruction, demo_key), so every demo's description is fixed by the run seed alone.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np
import torch

from pipeline.core.errors import CheckpointError, ValidationError
from pipeline.core.registry import Registry
from pipeline.core.threads import quiet_hf_loading, torch_threads
from pipeline.language.grammar import normalize_text, parse_instruction, realise


@runtime_checkable
class Paraphraser(Protocol):
    paraphraser_id: str

    def paraphrase(self, instruction: str, n: int, rng: np.random.Generator | None = None) -> list[str]:
        """``n`` distinct paraphrases of ``instruction`` (never the instruction itself)."""
        ...


PARAPHRASERS: Registry[Callable[..., Paraphraser]] = Registry("paraphraser")


def stable_seed(*parts: object) -> int:
    """A 63-bit seed from values, stable across processes (Python's ``hash`` is salted)."""
    digest = hashlib.sha256("\x1f".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


# --------------------------------------------------------------------------------------------
# Providers
# --------------------------------------------------------------------------------------------


def _distinct(draw: Callable[[], str], instruction: str, n: int, patience: int, who: str) -> list[str]:
    """Draw until ``n`` distinct texts that differ from the instruction (deterministic per rng);
    give up after ``patience`` draws in a row that brought nothing new."""
    original = normalize_text(instruction)
    seen: set[str] = set()
    out: list[str] = []
    misses = 0
    while len(out) < n and misses < patience:
        text = draw()
        key = normalize_text(text)
        if key != original and key not in seen:
            seen.add(key)
            out.append(text)
            misses = 0
        else:
            misses += 1
    if len(out) == n:
        return out
    raise ValidationError(f"{who}: found only {len(out)} distinct paraphrases of {instruction!r}; asked for {n}")


@PARAPHRASERS.register("template")
class TemplateParaphraser:
    """Offline grammar-based paraphrases; deterministic per (seed, instruction) or per given rng."""

    paraphraser_id = "template-v1"

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    def paraphrase(self, instruction: str, n: int, rng: np.random.Generator | None = None) -> list[str]:
        if n < 0:
            raise ValueError(f"n must be >= 0; got {n}")
        if rng is None:
            rng = np.random.default_rng(stable_seed("template", self.seed, normalize_text(instruction)))
        action = parse_instruction(instruction)
        return _distinct(lambda: realise(action, rng), instruction, n, patience=2000, who="template")


#: The paper's intent for its LLM paraphrases, as a prompt.
LOCAL_LM_PROMPT = (
    "Rephrase the following instruction for a robot arm. Keep exactly the same meaning: the same "
    "action, the same objects and the same target place. Use different wording. Reply with one "
    "rephrased instruction only.\nInstruction: {instruction}"
)
_ANSWER_CUE = "\nRephrased instruction:"
_LABEL = re.compile(r"^(?:rephrased instruction|rephrased|paraphrase|instruction|answer|output)\s*[:\-]\s*", re.I)
_BULLET = re.compile(r"^(?:[-*\u2022]|\d+[.)])\s*")


def clean_generation(text: str, instruction: str, max_words: int | None = None) -> str | None:
    """The first usable line of a model's answer, or None (empty, a copy, too long, no words)."""
    for line in text.splitlines():
        line = _BULLET.sub("", _LABEL.sub("", line.strip())).strip().strip("\"'`").strip()
        if line:
            break
    else:
        return None
    line = normalize_text(line)
    limit = max_words if max_words is not None else 3 * len(instruction.split()) + 10
    if not re.search(r"[a-z]", line) or line == normalize_text(instruction) or len(line.split()) > limit:
        return None
    return line


@PARAPHRASERS.register("local-lm")
class LocalLMParaphraser:
    """Paraphrases sampled from a local causal LM (e.g. Phi-3-mini-4k-instruct saved on disk).

    The model samples ``pool_size`` answers per instruction once (seeded by (seed, instruction)),
    cleans them (``clean_generation``) and keeps the distinct ones; ``paraphrase`` then picks from
    that pool with the caller's rng, so many demos share one generation pass.
    """

    def __init__(
        self,
        model_dir: str | Path | None = None,
        *,
        seed: int = 0,
        pool_size: int = 20,
        max_new_tokens: int = 48,
        temperature: float = 0.9,
        top_p: float = 0.95,
        num_threads: int = 2,
    ) -> None:
        if model_dir is None:
            raise CheckpointError(
                "the local-lm paraphraser needs model_dir (StoreConfig.paraphraser_model_dir): a directory "
                "written by transformers' save_pretrained() with a causal LM and its tokenizer"
            )
        path = Path(model_dir)
        if not (path / "config.json").is_file():
            raise CheckpointError(
                f"local-lm paraphraser: {str(path)!r} is not a model directory (no config.json). Give a "
                "directory written by transformers' save_pretrained() with a causal LM and its tokenizer "
                "(the paper used Phi-3-mini-4k-instruct); nothing is downloaded"
            )
        self.model_dir = path
        self.seed = seed
        self.pool_size = pool_size
        self.max_new_tokens = max_new_tokens
        self.temperature = temperature
        self.top_p = top_p
        self.num_threads = num_threads
        config_digest = hashlib.sha256((path / "config.json").read_bytes()).hexdigest()[:8]
        self.paraphraser_id = f"local-lm:{path.name}@{config_digest}/t{temperature}/p{top_p}/pool{pool_size}"
        self._pools: dict[str, list[str]] = {}
        self._model = None
        self._tokenizer = None

    def _load(self):
        if self._model is None:
            os.environ.setdefault("HF_HUB_OFFLINE", "1")
            # transformers is heavy and only this optional provider needs it (after HF_HUB_OFFLINE is set).
            from transformers import AutoModelForCausalLM, AutoTokenizer

            with quiet_hf_loading():
                self._tokenizer = AutoTokenizer.from_pretrained(str(self.model_dir), local_files_only=True)
                model = AutoModelForCausalLM.from_pretrained(str(self.model_dir), local_files_only=True)
            self._model = model.eval().requires_grad_(False)
        return self._model, self._tokenizer

    def build_prompt(self, instruction: str) -> str:
        _, tokenizer = self._load()
        request = LOCAL_LM_PROMPT.format(instruction=normalize_text(instruction))
        if getattr(tokenizer, "chat_template", None):
            return tokenizer.apply_chat_template(
                [{"role": "user", "content": request}], tokenize=False, add_generation_prompt=True
            )
        return request + _ANSWER_CUE

    def pool(self, instruction: str) -> list[str]:
        key = normalize_text(instruction)
        if key not in self._pools:
            self._pools[key] = self._generate_pool(instruction)
        return self._pools[key]

    def _generate_pool(self, instruction: str) -> list[str]:
        model, tokenizer = self._load()
        inputs = tokenizer(self.build_prompt(instruction), return_tensors="pt", add_special_tokens=False)
        if "attention_mask" not in inputs:
            inputs["attention_mask"] = torch.ones_like(inputs["input_ids"])
        pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
        with torch_threads(self.num_threads), torch.inference_mode(), torch.random.fork_rng(devices=[]):
            torch.manual_seed(stable_seed("local-lm", self.seed, normalize_text(instruction)))
            out = model.generate(
                **inputs,
                do_sample=True,
                temperature=self.temperature,
                top_p=self.top_p,
                max_new_tokens=self.max_new_tokens,
                num_return_sequences=self.pool_size,
                pad_token_id=pad_id,
            )
        new_tokens = out[:, inputs["input_ids"].shape[1] :]
        pool: list[str] = []
        for text in tokenizer.batch_decode(new_tokens, skip_special_tokens=True):
            cleaned = clean_generation(text, instruction)
            if cleaned is not None and cleaned not in pool:
                pool.append(cleaned)
        return pool

    def paraphrase(self, instruction: str, n: int, rng: np.random.Generator | None = None) -> list[str]:
        pool = self.pool(instruction)
        if len(pool) < n:
            raise ValidationError(
                f"local-lm ({self.model_dir}): only {len(pool)} usable paraphrases of {instruction!r} "
                f"among {self.pool_size} samples; asked for {n} (raise pool_size)"
            )
        if rng is None:
            rng = np.random.default_rng(stable_seed("local-lm-pick", self.seed, normalize_text(instruction)))
        return [pool[i] for i in rng.choice(len(pool), size=n, replace=False)]


@functools.lru_cache(maxsize=8)
def _template(seed: int) -> TemplateParaphraser:
    return TemplateParaphraser(seed)


def get_paraphraser(name: str = "template", **kwargs) -> Paraphraser:
    """A paraphraser by registry name (``template``; ``local-lm`` needs ``model_dir=``)."""
    return PARAPHRASERS.get(name)(**kwargs)


def demo_description(
    instruction: str, demo_key: str, seed: int, paraphraser: str | Paraphraser = "template"
) -> str:
    """The description of one demonstration: a paraphrase fixed by (seed, instruction, demo_key)."""
    provider = _template(seed) if paraphraser == "template" else paraphraser
    if isinstance(provider, str):
        provider = get_paraphraser(provider, seed=seed)
    rng = np.random.default_rng(stable_seed("demo", seed, normalize_text(instruction), demo_key))
    return provider.paraphrase(instruction, 1, rng)[0]
