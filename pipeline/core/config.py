"""One configuration object per run.

Every hyperparameter of the RWLA paper is a named field whose default is the paper's value
(Yang et al., Tables 3 and 5 and the appendix).  Sections are plain dataclasses so that a config
round-trips through JSON (``RunConfig.to_dict`` / ``RunConfig.from_dict``) and is recorded next to
every result a run writes (see ``pipeline.core.provenance``).  Mode fields are ``Mode`` enums
(``pipeline.core.modes``), checked whenever they are set; a lifelong algorithm's own parameters
are its section of ``RunConfig.algorithms``, defined next to the algorithm
(``pipeline.core.algorithm_config``).

Protocols (``paper`` / ``cpu`` / ``smoke``) are functions in ``pipeline.protocols`` that return a
``RunConfig`` with the reduced counts filled in; they never change a default here.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.core.algorithm_config import resolve_sections, upgrade_layout
from pipeline.core.errors import ValidationError
from pipeline.core.modes import (
    AdaptStart,
    BandReference,
    EdcFeatures,
    Head,
    Inference,
    InputNormalization,
    ModeFields,
    RenderProfile,
    RetrievalDistance,
    Tokenization,
    VectorDtype,
    WeightNorm,
    Weighting,
    plain,
)

# --------------------------------------------------------------------------------------------
# Simulation
# --------------------------------------------------------------------------------------------

#: Episode step caps per suite (LeRobot's LIBERO caps; different_scenes has long-horizon tasks).
DEFAULT_STEP_CAPS: dict[str, int] = {
    "libero_spatial": 280,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_different_scenes": 400,
}

#: The cap of every other suite: LIBERO's own evaluation convention (``eval.max_steps: 600`` in
#: its lifelong configs, one value for all of its suites).
LIBERO_EVAL_MAX_STEPS = 600


def check_render_threads(threads: int | None) -> None:
    """``EnvConfig.render_threads`` is None (Mesa's own default) or an int >= 0 (0: the calling thread)."""
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 0):
        raise ValidationError(f"env.render_threads must be None or an integer >= 0; got {threads!r}")


@dataclass
class EnvConfig(ModeFields):
    section = "env"

    camera_size: int = 128
    #: Multisample anti-aliasing samples of the offscreen renderer.  0 renders ~25% faster on the
    #: CPU (benchmarks/render_settings.py); images stay faithful at 128x128.
    render_msaa_samples: int = 0
    #: What the cameras draw (``pipeline.sim.render_profile``): "full" = the package's meshes;
    #: "lowpoly" = visual-only meshes simplified to 4,000 triangles each, ~2x the rendered steps
    #: per second (docs/experts.md, "Render profiles").  Recorded with every demo, store and
    #: checkpoint; frames of two profiles are never mixed.  Default "full": LIBERO's own rendering,
    #: that of official LIBERO demo files and of every run measured before profiles existed (a
    #: lowpoly-trained policy was measured no worse, on one training per arm).
    render_profile: RenderProfile = RenderProfile.FULL
    #: Skip two pieces of robosuite's per-substep work that change nothing (``LiberoEnv``: the
    #: controller's repeated ``mj_forward``, the loop over disabled observables): the same sim
    #: states bit for bit, faster steps.  Off only to measure what it saves.
    skip_redundant_substep_work: bool = True
    #: Rasterizer threads of the CPU renderer per process (Mesa llvmpipe's ``LP_NUM_THREADS``,
    #: ``pipeline.sim.render_threads``); 0 draws on the calling thread.  None (the default) keeps
    #: the environment's value, else Mesa's own (one thread per CPU).  Pixels are identical under
    #: any count (tested); on this 2-core box no count was measured faster than Mesa's default
    #: beyond the box's own drift (docs/experts.md, "Render threads").
    render_threads: int | None = None
    #: Zero-action steps after ``set_init_state``: LIBERO's init states are off equilibrium and
    #: objects settle within ~4 steps.  Used identically for demos and rollouts.
    settle_steps: int = 10
    step_caps: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_STEP_CAPS))
    #: Init-state indices (of the package's 50 per task) reserved for deployment scenarios.  Demos
    #: for training never use them; review rollouts and test episodes only use them.
    deploy_init_states: list[int] = field(default_factory=lambda: list(range(30, 50)))

    def __post_init__(self) -> None:
        check_render_threads(self.render_threads)

    def step_cap(self, suite: str) -> int:
        """``step_caps[suite]``, else LIBERO's own cap for every suite (``LIBERO_EVAL_MAX_STEPS``)."""
        return int(self.step_caps.get(suite, LIBERO_EVAL_MAX_STEPS))

    def train_init_states(self, n_init_states: int = 50) -> list[int]:
        reserved = set(self.deploy_init_states)
        return [i for i in range(n_init_states) if i not in reserved]


# --------------------------------------------------------------------------------------------
# Demonstrations
# --------------------------------------------------------------------------------------------


@dataclass
class DemoConfig:
    n_demos_per_task: int = 30
    #: Expert steps recorded after the goal predicate first holds (release, retreat, hold).
    post_success_steps: int = 15
    #: DART-style noise: std of Gaussian noise added to the executed action (the recorded label is
    #: the expert's clean action, so the data shows corrections).  0 disables.  0.1 by default: on
    #: clean demos the single-task policy missed grasps by ~1 cm on some training seeds and had no
    #: data to recover from; DART demos fixed every such case measured (docs/policy.md).
    dart_noise_std: float = 0.1
    #: Randomisation of the expert's timing and waypoints per demo (fraction of nominal values).
    timing_jitter: float = 0.15
    waypoint_jitter_m: float = 0.005
    #: Worker processes for generation; 0 means one per core.
    n_workers: int = 0
    out_dir: str = "data/demos"


# --------------------------------------------------------------------------------------------
# Encoders and the embedding memory
# --------------------------------------------------------------------------------------------


@dataclass
class EncoderConfig:
    image_encoder: str = "efficientnet-lite0"
    #: Only for the r3m-* encoders: path to R3M's model.pt.
    image_checkpoint: str | None = None
    language_encoder: str = "all-MiniLM-L6-v2"
    batch_size: int = 64
    num_threads: int = 2


@dataclass
class StoreConfig(ModeFields):
    section = "store"

    #: LanceDB URI: a local directory or an object-store URI (s3://..., gs://...).
    uri: str = "data/memory"
    #: Frame-embedding format (``store.codec``): float32, float16, or u8-sqrt / u5-sqrt codes over
    #: the image encoder's output range (bytes per frame and success parity: docs/memory.md).
    dtype: VectorDtype = VectorDtype.FLOAT32
    #: Extra augmented embedding variants per frame (translation, colour jitter); 0 = none.  The
    #: paper trains with augmentation: the ``paper`` protocol stores 4 variants (``pipeline.demos.augment``).
    n_aug: int = 0
    #: Demos added to the memory M per arrival stage (the paper: 8 per task).
    n_memory_per_stage: int = 8
    #: Memory size (demos) above which retrieval builds an ANN index instead of brute force.
    index_threshold: int = 100_000
    #: Exact retrieval holds M's retrieval vectors in RAM up to this many MiB and answers repeated
    #: queries from there (``store.vector_search``); 1e5 demos of 1280 + 384 float32 take 635 MiB.
    #: Larger memories search LanceDB on every query; 0 always does.
    retrieval_ram_mb: int = 1024
    #: Each demo's own description is a paraphrase of its instruction (the paper used an LLM):
    #: ``pipeline.language.paraphrase`` provider name, its model directory (``local-lm`` only) and the seed
    #: that fixes every demo's paraphrase.  A data seed, not the training seed: one store serves
    #: all training seeds.
    paraphraser: str = "template"
    paraphraser_model_dir: str | None = None
    description_seed: int = 0

    def __post_init__(self) -> None:
        for name in ("n_aug", "index_threshold", "retrieval_ram_mb"):
            if getattr(self, name) < 0:
                raise ValidationError(f"store.{name} must be >= 0; got {getattr(self, name)}")
        if self.n_memory_per_stage < 1:
            raise ValidationError(f"store.n_memory_per_stage must be >= 1; got {self.n_memory_per_stage}")


# --------------------------------------------------------------------------------------------
# Policy and lifelong training (paper Table 3 / Table 5)
# --------------------------------------------------------------------------------------------


#: The default ``PolicyConfig.proprio_keys`` (and ``WindowDataset``'s).
DEFAULT_PROPRIO_KEYS: tuple[str, ...] = ("joint_states", "gripper_states", "ee_pos")


@dataclass
class PolicyConfig(ModeFields):
    section = "policy"

    image_embed_dim: int = 64
    language_embed_dim: int = 64
    proprio_embed_dim: int = 64
    #: Hidden width of the per-modality input MLPs (image, language, proprio -> *_embed_dim).
    input_mlp_hidden: int = 256
    #: FrameArrays fields concatenated into the proprio input.  Default: joint 7 + gripper 2 (the
    #: paper's 9-d proprio) + the hand position 3.  With the position, libero_object task 2 went
    #: from 0/20 to 11/20 single-task and the multitask reference reached 195/200 (docs/policy.md).
    #: No "ee_ori": its axis-angle wraps at +-pi (a discontinuity, std 3.1 in our demos).
    proprio_keys: list[str] = field(default_factory=lambda: list(DEFAULT_PROPRIO_KEYS))
    #: "modality" = one token per modality per step (LIBERO); "concat" = one token per step.
    tokenization: Tokenization = Tokenization.MODALITY
    #: "none" feeds the embeddings and proprio as stored; "standardize" subtracts the per-dimension
    #: mean and divides by the std of the first stage's frames (kept in the policy's state, so
    #: checkpoints, rollouts and reviews apply the same affine map).  Unscaled, 1 cm of hand
    #: height or the gripper opening (std 0.008) is nearly invisible next to joint angles (~1 rad).
    #: Default "standardize": single-task success on libero_object task 1 went from 0/20 to 17/20
    #: with it (docs/policy.md, the lever table).
    input_normalization: InputNormalization = InputNormalization.STANDARDIZE
    history: int = 10
    n_layers: int = 4
    n_heads: int = 6
    head_dim: int = 64
    mlp_dim: int = 256
    dropout: float = 0.1
    gmm_hidden: int = 1024
    gmm_layers: int = 2
    gmm_modes: int = 5
    gmm_min_std: float = 1e-4
    #: "gmm" (the paper's) or "deterministic": one tanh mean with a fixed unit std, so the NLL is
    #: half the squared error plus a constant (an MSE head for comparison).
    head: Head = Head.GMM
    action_dim: int = 7
    #: Inference: "mode" takes the mean of the most likely component, "sample" samples.
    inference: Inference = Inference.MODE


@dataclass
class TrainConfig:
    algorithm: str = "er"
    batch_size: int = 32
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 1e-4
    grad_clip: float = 100.0
    #: Cosine schedule per stage (LIBERO: T_max = epochs of the stage, eta_min 1e-5).
    lr_min: float = 1e-5
    #: Linear learning-rate warmup over the first steps of every ``train_epochs`` call (0 = none,
    #: the paper's and LIBERO's).  A fresh AdamW moves every weight by ~lr on its first step; from
    #: a converged GMM policy that throws the NLL from -25 to +1342 on step 1 of a review's local
    #: adaptation (docs/review.md), so the adaptation first re-learns what theta already knew.
    warmup_steps: int = 0
    n_epochs: int = 50
    #: Epochs between success evaluations during a stage (0 disables evaluation).
    eval_every: int = 10
    eval_episodes: int = 20
    #: Memory batch size for ER/AGEM (LIBERO concatenates a batch of the same size).
    replay_batch_size: int = 32
    num_threads: int = 2


# --------------------------------------------------------------------------------------------
# Review (RWLA) and testing
# --------------------------------------------------------------------------------------------

#: Retrieval weights (alpha_v, alpha_l) per suite, from the paper.
DEFAULT_RETRIEVAL_WEIGHTS: dict[str, tuple[float, float]] = {
    "libero_spatial": (1.0, 0.5),
    "libero_object": (1.0, 0.5),
    "libero_goal": (0.5, 1.0),
    "libero_different_scenes": (1.0, 0.1),
    # Not the paper's: libero_different_scenes is 20 of libero_90's tasks, so libero_90 takes its value.
    "libero_90": (1.0, 0.1),
}

#: (alpha_v, alpha_l) of a suite that neither has its own entry nor derives from one that has
#: (below): both terms alike, which under the default "scaled" distance means each term counts by
#: its spread over M.
FALLBACK_RETRIEVAL_WEIGHTS: tuple[float, float] = (1.0, 1.0)


#: The values of ``ReviewConfig``'s modes, as plain strings in declaration order.
WEIGHTING_MODES = Weighting.values()
BAND_REFERENCES = BandReference.values()
WEIGHT_NORMS = WeightNorm.values()
ADAPT_STARTS = AdaptStart.values()
RETRIEVAL_DISTANCES = RetrievalDistance.values()


@dataclass
class ReviewConfig(ModeFields):
    section = "review"

    weighting: Weighting = Weighting.RWLA  # "rwla" (selective) or "rula" (uniform)
    n_review_rollouts: int = 10
    k: int = 8
    retrieval_weights: dict[str, tuple[float, float]] = field(
        default_factory=lambda: dict(DEFAULT_RETRIEVAL_WEIGHTS)
    )
    #: How D_R weighs its two terms (``RETRIEVAL_DISTANCES``): "paper" = ``alpha_v * L2(scene) +
    #: alpha_l * L2(language)``; "scaled" = each term divided by its median pairwise distance over
    #: the memory M first (``store.search.scale_aware_weights``).  Default "scaled": with pooled
    #: EfficientNet-Lite0 scene keys (distances ~10-15) the language gap (~0.5) barely counts, and
    #: offline retrieval accuracy on libero_goal was 0.20 with "paper" against 0.86 (docs/review.md).
    retrieval_distance: RetrievalDistance = RetrievalDistance.SCALED
    max_failed_rollouts: int = 5
    smooth_window: int = 5
    low_frac: float = 1 / 8
    high_frac: float = 1 / 3
    pad: int = 15
    #: What the band fractions are of: "max" = the smoothed EDC's maximum (the paper), "range" =
    #: min + frac * (max - min), for encoders whose EDC never approaches 0 (docs/review.md).
    band_reference: BandReference = BandReference.MAX
    #: What the EDM compares (``pipeline.review.weighting.EDC_FEATURES``).  The default differs from the
    #: paper's reading ("agentview" = raw pooled agentview embeddings; the paper names no camera):
    #: "agentview_rel" (each frame minus its episode's first frame) removes the render-to-render
    #: offset that keeps the raw curve's floor above the band; on 329 real failed pairs its band
    #: covered the true divergence frame 176 times against 39 by chance, the raw one 0 times
    #: (docs/review.md, "divergence localisation").
    edc_features: EdcFeatures = EdcFeatures.AGENTVIEW_REL
    seg_bonus: float = 0.3
    clip_max: float = 2.0
    #: How a demo's clipped weights are normalised: "mean" = mean 1 per demo (every demo keeps the
    #: weight of its frame count, as with uniform weights), "l1" = sum 1 per demo (the paper's
    #: wording; with the batch-normalised loss every demo then counts equally whatever its length).
    weight_norm: WeightNorm = WeightNorm.MEAN
    adapt_epochs: int = 20
    #: How the local adaptation's optimiser starts (``ADAPT_STARTS``): "fresh" = a new AdamW at
    #: ``TrainConfig.lr`` (the paper), "warmup" = the same with a linear warmup over
    #: ``adapt_warmup_steps``, "low_lr" = a new AdamW at ``adapt_low_lr``, "prewarmed" = Adam's
    #: moments first filled over ``adapt_prewarm_steps`` batches of the retrieved demos at lr 0,
    #: "carried" = the lifelong run's last optimiser state (its ``resume.pt``), at ``TrainConfig.lr``.
    #: The default differs from the paper: on real reviews only "low_lr" kept the first epoch's NLL
    #: on the retrieved demos no worse than theta's (docs/review.md, "adaptation starts").
    adapt_start: AdaptStart = AdaptStart.LOW_LR
    adapt_warmup_steps: int = 50
    adapt_low_lr: float = 1e-5
    adapt_prewarm_steps: int = 50
    #: Inference of review rollouts and tests: None = the policy's (``PolicyConfig.inference``),
    #: "sample" draws actions (episodes then differ per episode index, not only per init state).
    rollout_inference: Inference | None = None
    n_test_episodes: int = 20
    #: Also test the unadapted base policy on the same init states.
    test_base: bool = True
    #: Rollout worker processes for review and test episodes (0 = one per core).
    n_workers: int = 0
    #: Adaptation-epochs sweep (the paper's Table 2).
    sweep_adapt_epochs: list[int] = field(default_factory=lambda: [15, 20, 25])
    #: Selective-weighting sensitivity sweep (the appendix figure): each list is varied on its own
    #: around the defaults above (one-at-a-time, not a full grid).
    sweep_low_fracs: list[float] = field(default_factory=lambda: [1 / 16, 1 / 8, 1 / 4])
    sweep_high_fracs: list[float] = field(default_factory=lambda: [1 / 4, 1 / 3, 1 / 2])
    sweep_pads: list[int] = field(default_factory=lambda: [5, 15, 25])
    #: LoRA-FT reference (appendix): adapter rank and scale (scale = alpha / rank), epochs on all of
    #: the target task's demos after multitask pre-training.
    lora_rank: int = 8
    lora_alpha: float = 16.0
    lora_epochs: int = 20

    def __post_init__(self) -> None:
        # The mode fields were checked as they were set (``ModeFields``).
        for name in ("adapt_warmup_steps", "adapt_prewarm_steps"):
            if getattr(self, name) < 1:
                raise ValidationError(f"review.{name} must be >= 1; got {getattr(self, name)}")
        if not self.adapt_low_lr > 0:
            raise ValidationError(f"review.adapt_low_lr must be > 0; got {self.adapt_low_lr}")

    def alphas(self, suite: str) -> tuple[float, float]:
        """``retrieval_weights[suite]``; a LIBERO-PRO perturbation suite (``libero_object_swap``, ...)
        keeps the task structure of the suite its name extends and takes that suite's weights (the
        longest such prefix); any other suite ``FALLBACK_RETRIEVAL_WEIGHTS``."""
        if suite in self.retrieval_weights:
            a_v, a_l = self.retrieval_weights[suite]
        else:
            bases = [name for name in self.retrieval_weights if suite.startswith(name + "_")]
            a_v, a_l = self.retrieval_weights[max(bases, key=len)] if bases else FALLBACK_RETRIEVAL_WEIGHTS
        return float(a_v), float(a_l)


# --------------------------------------------------------------------------------------------
# Fields added after configs were recorded
# --------------------------------------------------------------------------------------------

#: (section, field) -> the value every config recorded before the field existed ran with.  A
#: recorded config without the field reads as one with that value (``fill_fields_added_later``),
#: and keys that hash a config leave the field out while it has that value
#: (``without_fields_at_their_earlier_value``), so nothing recorded before is re-keyed.
FIELDS_ADDED_LATER: dict[tuple[str, str], Any] = {
    ("env", "render_profile"): "full",
    ("env", "render_threads"): None,
}


def fill_fields_added_later(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` (a config dict, sections as dicts; changed in place) with every field of
    ``FIELDS_ADDED_LATER`` it lacks set to its earlier value."""
    for (section, name), value in FIELDS_ADDED_LATER.items():
        if isinstance(data.get(section), dict):
            data[section].setdefault(name, value)
    return data


def without_fields_at_their_earlier_value(section: str, values: dict[str, Any]) -> dict[str, Any]:
    """A copy of one section's dict without the fields of ``FIELDS_ADDED_LATER`` that still hold
    their earlier value (what a hash of the section must not see)."""
    return {k: v for k, v in values.items()
            if (section, k) not in FIELDS_ADDED_LATER or v != FIELDS_ADDED_LATER[(section, k)]}


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


@dataclass
class RunConfig:
    suite: str = "libero_object"
    #: Task indices of the suite to use (None = all); stage order follows this list.  Overrides may
    #: name tasks by their LIBERO name; ``pipeline.protocols.resolve_config`` turns them into indices.
    tasks: list[int] | None = None
    seed: int = 1
    seeds: list[int] = field(default_factory=lambda: [1, 21, 42])
    protocol: str = "paper"
    run_dir: str = "runs/default"
    env: EnvConfig = field(default_factory=EnvConfig)
    demos: DemoConfig = field(default_factory=DemoConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    store: StoreConfig = field(default_factory=StoreConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    #: Algorithm name -> that algorithm's own parameters (``pipeline.core.algorithm_config``): the
    #: section of every algorithm with parameters registered in this process, with its defaults
    #: where none was given, e.g. ``algorithms.ewc.lambda_``.  Every run records all of them.
    algorithms: dict[str, Any] = field(default_factory=dict)
    review: ReviewConfig = field(default_factory=ReviewConfig)

    def __post_init__(self) -> None:
        self.algorithms = resolve_sections(self.algorithms)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (modes as strings); ``algorithms`` holds every registered section."""
        data = dataclasses.asdict(self)
        data["algorithms"] = {name: dataclasses.asdict(section) if dataclasses.is_dataclass(section) else section
                              for name, section in resolve_sections(self.algorithms).items()}
        return plain(data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    def algorithm_config(self, name: str) -> Any:
        """The section of algorithm ``name`` (None if it has no parameters here)."""
        return resolve_sections(self.algorithms).get(name)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RunConfig":
        """The config of a ``to_dict`` dict; unknown fields raise.

        Also reads the flat layout written before the per-algorithm sections (``train.ewc_lambda``,
        ``train.ewc_gamma``, ``train.packnet_prune_ratio``, ``train.packnet_post_prune_epochs`` in old
        ``config.json``, ``provenance.json``, ``resume.pt`` and result files): those values move to
        ``algorithms.ewc`` / ``algorithms.packnet`` (``algorithm_config.upgrade_layout``), so an old
        file loads to the same effective values."""
        return _from_dict(cls, upgrade_layout(data))

    @classmethod
    def from_json(cls, path: str | Path) -> "RunConfig":
        return cls.from_dict(json.loads(Path(path).read_text()))


def _from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Build a (nested) dataclass from a dict, refusing unknown keys so typos fail loudly."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise ValidationError(f"unknown {cls.__name__} field(s): {sorted(unknown)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        section = _SECTION_TYPES.get(name) if cls is RunConfig else None
        if section is not None and isinstance(value, dict):
            kwargs[name] = _from_dict(section, value)
        elif name == "betas":
            kwargs[name] = tuple(value)
        elif name == "retrieval_weights":
            kwargs[name] = {suite: tuple(w) for suite, w in value.items()}
        else:
            kwargs[name] = value
    return cls(**kwargs)


_SECTION_TYPES: dict[str, type] = {
    "env": EnvConfig,
    "demos": DemoConfig,
    "encoder": EncoderConfig,
    "store": StoreConfig,
    "policy": PolicyConfig,
    "train": TrainConfig,
    "review": ReviewConfig,
}
