"""Demo descriptions: template paraphrases of all 50 instructions, the local-LM provider on a tiny
randomly initialised GPT-2 saved in a temp dir, and the image augmentations of the store."""

from __future__ import annotations

import colorsys
import re

import numpy as np
import pytest

from pipeline.demos.augment import _hsv_to_rgb, _rgb_to_hsv, augment_images, color_jitter, random_translate
from pipeline.core.errors import CheckpointError, UnknownNameError, ValidationError
from pipeline.language.grammar import Unparsed, noun_phrase_forms, parse_instruction
from pipeline.language.paraphrase import (
    LOCAL_LM_PROMPT,
    PARAPHRASERS,
    LocalLMParaphraser,
    TemplateParaphraser,
    clean_generation,
    demo_description,
    get_paraphraser,
)
from pipeline.sim.suites import SUITES, list_tasks

ALL_INSTRUCTIONS = sorted({t.language for s in SUITES for t in list_tasks(s)})


def test_the_four_suites_have_50_tasks():
    assert sum(len(list_tasks(s)) for s in SUITES) == 50
    assert len(ALL_INSTRUCTIONS) == 47  # different_scenes repeats 3 instructions in other scenes


@pytest.mark.parametrize("instruction", ALL_INSTRUCTIONS)
def test_every_instruction_parses_and_has_at_least_10_distinct_paraphrases(instruction):
    assert not isinstance(parse_instruction(instruction), Unparsed)
    out = TemplateParaphraser(seed=0).paraphrase(instruction, 20)
    assert len(out) == 20 and len({p.lower() for p in out}) == 20
    assert instruction not in out
    for text in out:
        assert "  " not in text and not re.search(r"\b(\w+) \1\b", text), text  # no "the the", "it it"
        assert not text.endswith((",", ";", " and", " then", " the")), text


def _words_present(text: str, alternatives: tuple[str, ...]) -> bool:
    return any(re.search(rf"\b{re.escape(a)}\b", text) for a in alternatives)


@pytest.mark.parametrize("instruction", ALL_INSTRUCTIONS)
def test_paraphrases_keep_the_object_and_target_identifiable(instruction):
    action = parse_instruction(instruction)
    phrases = [getattr(action, f) for f in ("obj", "target") if getattr(action, f, None) is not None]
    if hasattr(action, "first"):  # "open the top drawer and put the bowl inside"
        phrases = [action.first.obj, action.then.obj]
    required = [forms for np_ in phrases for forms in noun_phrase_forms(np_)]
    assert required
    for text in TemplateParaphraser(seed=1).paraphrase(instruction, 15):
        for alternatives in required:
            assert _words_present(text, alternatives), (text, alternatives)


def test_action_words_survive_for_opposite_instructions():
    # "open" and "close" of the same drawer are different tasks: no paraphrase may cross over.
    opened = TemplateParaphraser(0).paraphrase("open the top drawer of the cabinet", 30)
    closed = TemplateParaphraser(0).paraphrase("close the top drawer of the cabinet", 30)
    assert all(re.search(r"\bopen(ed)?\b", t) and not re.search(r"\b(close|closed|shut)\b", t) for t in opened)
    assert all(re.search(r"\b(close|closed|shut)\b", t) and not re.search(r"\bopen", t) for t in closed)


def test_template_is_deterministic_per_seed():
    ins = "pick up the black bowl next to the ramekin and place it on the plate"
    assert TemplateParaphraser(3).paraphrase(ins, 12) == TemplateParaphraser(3).paraphrase(ins, 12)
    assert TemplateParaphraser(3).paraphrase(ins, 12) != TemplateParaphraser(4).paraphrase(ins, 12)
    a = TemplateParaphraser(0).paraphrase(ins, 5, np.random.default_rng(7))
    assert a == TemplateParaphraser(99).paraphrase(ins, 5, np.random.default_rng(7))  # rng wins over seed


def test_unknown_instructions_still_get_10_paraphrases_that_keep_their_words():
    ins = "stack the red block on the blue block"
    out = TemplateParaphraser(0).paraphrase(ins, 10)
    assert len(set(out)) == 10 and all(ins in t for t in out)


def test_demo_description_is_fixed_per_demo_and_varies_across_demos():
    ins = "pick up the alphabet soup and place it in the basket"
    keys = [f"demo_{i}" for i in range(30)]
    first = [demo_description(ins, k, seed=1) for k in keys]
    assert first == [demo_description(ins, k, seed=1) for k in keys]
    assert len(set(first)) >= 20
    assert first != [demo_description(ins, k, seed=2) for k in keys]
    assert demo_description(ins, "demo_0", 1, paraphraser=TemplateParaphraser(1)) == first[0]


def test_registry_names_and_errors(tmp_path):
    assert PARAPHRASERS.names() == ["local-lm", "template"]
    with pytest.raises(UnknownNameError, match="template"):
        get_paraphraser("phi3")
    with pytest.raises(CheckpointError, match="needs model_dir"):
        demo_description("open the microwave", "demo_0", 0, paraphraser="local-lm")
    with pytest.raises(CheckpointError, match=str(tmp_path / "phi3")):
        get_paraphraser("local-lm", model_dir=tmp_path / "phi3")
    with pytest.raises(ValidationError, match="only"):
        TemplateParaphraser(0).paraphrase("open the microwave", 100_000)


def test_minilm_still_recognises_the_task_of_a_paraphrase():
    """Nearest original instruction of each paraphrase (MiniLM) is its own, for object and goal."""
    from models.encoders import get_language_encoder  # torch and MiniLM: heavy, only this test needs them

    lang = get_language_encoder(num_threads=1)
    for suite in ("libero_object", "libero_goal"):
        sources = [t.language for t in list_tasks(suite)]
        texts, own = [], []
        for i, ins in enumerate(sources):
            texts += TemplateParaphraser(5).paraphrase(ins, 5)
            own += [i] * 5
        nearest = (lang.encode(texts) @ lang.encode(sources).T).argmax(axis=1)
        assert (nearest == np.array(own)).mean() >= 0.95, suite


# --------------------------------------------------------------------------------------------
# local-lm provider on a tiny random GPT-2 built here (no downloads)
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_lm_dir(tmp_path_factory):
    # torch, tokenizers, transformers: heavy, only the local-lm tests need them.
    import torch
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import GPT2Config, GPT2LMHeadModel, PreTrainedTokenizerFast

    corpus = " ".join(ALL_INSTRUCTIONS) + " " + LOCAL_LM_PROMPT + " rephrased instruction grab set"
    words = sorted(set(re.findall(r"[a-z]+|[^\sa-z]", corpus.lower())))
    vocab = {w: i for i, w in enumerate(["<pad>", "<unk>", "<eos>", *words])}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    tok.decoder = decoders.WordPiece()
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<unk>", pad_token="<pad>", eos_token="<eos>")
    path = tmp_path_factory.mktemp("tiny_lm")
    fast.save_pretrained(path)
    torch.manual_seed(0)
    config = GPT2Config(
        vocab_size=len(vocab), n_positions=256, n_embd=32, n_layer=2, n_head=2, bos_token_id=2, eos_token_id=2, pad_token_id=0
    )
    GPT2LMHeadModel(config).save_pretrained(path)
    return path


def test_local_lm_prompt_states_the_papers_intent(tiny_lm_dir):
    lm = LocalLMParaphraser(tiny_lm_dir, pool_size=4, max_new_tokens=8)
    prompt = lm.build_prompt("Pick up the ketchup and place it in the basket.")
    assert "pick up the ketchup and place it in the basket" in prompt
    assert "same meaning" in prompt and prompt.endswith("Rephrased instruction:")


def test_local_lm_uses_the_tokenizers_chat_template(tiny_lm_dir):
    lm = LocalLMParaphraser(tiny_lm_dir, pool_size=4, max_new_tokens=8)
    _, tokenizer = lm._load()
    tokenizer.chat_template = "{% for m in messages %}<|user|>{{ m['content'] }}<|end|>{% endfor %}<|assistant|>"
    prompt = lm.build_prompt("turn on the stove")
    assert prompt.startswith("<|user|>Rephrase") and prompt.endswith("<|end|><|assistant|>")


def test_local_lm_generation_is_deterministic_per_seed_and_cleaned(tiny_lm_dir):
    ins = "pick up the ketchup and place it in the basket"
    a = LocalLMParaphraser(tiny_lm_dir, seed=0, pool_size=6, max_new_tokens=8)
    b = LocalLMParaphraser(tiny_lm_dir, seed=0, pool_size=6, max_new_tokens=8)
    c = LocalLMParaphraser(tiny_lm_dir, seed=1, pool_size=6, max_new_tokens=8)
    pool = a.pool(ins)
    assert pool == b.pool(ins) and pool != c.pool(ins)
    assert 3 <= len(pool) <= 6 and len(set(pool)) == len(pool)
    assert all(t == t.strip().lower() and "\n" not in t and t != ins for t in pool)
    picked = a.paraphrase(ins, 3, np.random.default_rng(0))
    assert len(set(picked)) == 3 and set(picked) <= set(pool)
    assert picked == b.paraphrase(ins, 3, np.random.default_rng(0))
    with pytest.raises(ValidationError, match="raise pool_size"):
        a.paraphrase(ins, 7)
    text = demo_description(ins, "demo_3", seed=0, paraphraser=a)
    assert text in pool


def test_clean_generation():
    ins = "turn on the stove"
    assert clean_generation('Rephrased instruction: "Switch on the stove."\nmore text', ins) == "switch on the stove"
    assert clean_generation("\n  1. Please switch the stove on.", ins) == "please switch the stove on"
    assert clean_generation("- Turn on the stove.", ins) is None  # a copy of the instruction
    assert clean_generation("   \n ", ins) is None
    assert clean_generation("...", ins) is None
    assert clean_generation(" ".join(["stove"] * 50), ins) is None


# --------------------------------------------------------------------------------------------
# Augmentations (pipeline/demos/augment.py)
# --------------------------------------------------------------------------------------------


def _images(n=4, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, 32, 40, 3), dtype=np.uint8)


def test_random_translate_is_an_edge_padded_shift():
    x = _images()
    out = random_translate(x, np.random.default_rng(0), max_shift=8)
    assert out.shape == x.shape and out.dtype == np.uint8
    assert np.array_equal(out, random_translate(x, np.random.default_rng(0), max_shift=8))
    assert not np.array_equal(out, random_translate(x, np.random.default_rng(1), max_shift=8))
    padded = np.pad(x, ((0, 0), (8, 8), (8, 8), (0, 0)), mode="edge")
    for i in range(len(x)):  # each output is a window of the edge-padded image, offset <= 8
        hits = [
            (dy, dx)
            for dy in range(17)
            for dx in range(17)
            if np.array_equal(padded[i, dy : dy + 32, dx : dx + 40], out[i])
        ]
        assert hits
    assert np.array_equal(random_translate(x, np.random.default_rng(0), max_shift=0), x)


def test_color_jitter_is_deterministic_and_identity_at_zero_strength():
    x = _images(seed=1)
    a = color_jitter(x, np.random.default_rng(3))
    assert a.shape == x.shape and a.dtype == np.uint8
    assert np.array_equal(a, color_jitter(x, np.random.default_rng(3)))
    assert np.abs(a.astype(int) - x).mean() > 2
    same = color_jitter(x, np.random.default_rng(3), 0.0, 0.0, 0.0, 0.0)
    assert np.abs(same.astype(int) - x).max() <= 1


def test_hsv_round_trip_matches_colorsys():
    rgb = np.random.default_rng(2).uniform(0, 1, (50, 3))
    hsv = _rgb_to_hsv(rgb)
    np.testing.assert_allclose(hsv, [colorsys.rgb_to_hsv(*p) for p in rgb], atol=1e-9)
    np.testing.assert_allclose(_hsv_to_rgb(hsv), rgb, atol=1e-9)


def test_augment_images_and_validation():
    x = _images(seed=4)
    out = augment_images(x, np.random.default_rng(0))
    assert out.shape == x.shape and np.array_equal(out, augment_images(x, np.random.default_rng(0)))
    with pytest.raises(ValidationError, match="uint8"):
        random_translate(x.astype(np.float32), np.random.default_rng(0))
    with pytest.raises(ValidationError, match=r"\(N, H, W, 3\)"):
        color_jitter(x[0], np.random.default_rng(0))
