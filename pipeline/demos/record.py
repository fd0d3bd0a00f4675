"""Recording scripted demonstrations in the real LIBERO sim: one init state -> one ``Demo``.

Recording (``DemoRecorder.record`` / ``record_demo``) runs in two passes, because rendering two
cameras costs ~10x a bare sim step:

1. the expert acts in an env without cameras from a package init state (``LiberoEnv.reset``);
   optional DART noise perturbs the *executed* action (clean + N(0, dart_noise_std), clipped),
   while the recorded label is the expert's clean action.  Only episodes in which the expert
   finished within the suite's step cap with the goal predicate holding at the end are kept;
   under DART noise a failed expert gets one clean try (``rollout_with_clean_fallback``);
2. both cameras are rendered by replaying the recorded sim states in an env with cameras
   (``LiberoEnv.set_sim_state``), exactly as LIBERO's own ``create_dataset.py`` renders its datasets,
   after giving that env the recording env's fixture layout (LIBERO samples fixture poses into the
   model at every reset; they are not in the sim state).  ``pipeline.demos.replay`` checks that
   this equals a live rollout with cameras: bit for bit (docs/demos.md).

A demo's seed is a pure function of (run seed, suite, task, init state) (``demo_seed``), so the
same init state always records the same demo.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np
from tqdm import tqdm

from pipeline.core.config import RunConfig
from pipeline.core.errors import ValidationError
from pipeline.demos.types import Demo
from pipeline.sim.envs import LiberoEnv
from pipeline.sim.experts import make_expert
from pipeline.sim.suites import TaskInfo, get_init_state, get_task, suite_seed_index

__all__ = [
    "ActionSource",
    "DemoRecorder",
    "Rollout",
    "apply_model_layout",
    "dart_perturb",
    "demo_seed",
    "model_layout",
    "record_demo",
    "render_states",
    "rollout_with_clean_fallback",
    "run_rollout",
]


@dataclass
class Rollout:
    """A camera-less episode: what the expert did and the sim states it went through."""

    states: np.ndarray  #: (T, S) state before action t
    actions: np.ndarray  #: (T, 7) clean expert actions
    executed_actions: np.ndarray  #: (T, 7) what the env executed
    success: bool  #: goal predicate holds after the last action
    success_step: int | None  #: first step after which the predicate held
    finished: bool  #: the expert said it was done (success + post-success steps, or gave up)
    model_body_pos: np.ndarray | None = None  #: (B, 3) body poses of the model during the episode
    model_body_quat: np.ndarray | None = None  #: (B, 4)

    @property
    def kept(self) -> bool:
        return self.finished and self.success

    @property
    def failure_reason(self) -> str | None:
        if self.kept:
            return None
        if not self.finished:
            return "step cap reached before the expert finished"
        if self.success_step is None:
            return "expert gave up without reaching the goal"
        return "goal predicate no longer held when the expert finished"


def demo_seed(base_seed: int, suite: str, task_index: int, init_state_index: int) -> int:
    """The seed of one demo: a pure function of (run seed, suite, task, init state), so a resumed
    or re-run generation records the same demo for the same init state."""
    seq = np.random.SeedSequence([int(base_seed), suite_seed_index(suite), int(task_index), int(init_state_index)])
    return int(seq.generate_state(1, dtype=np.uint32)[0])


def dart_perturb(action: np.ndarray, noise_std: float, rng: np.random.Generator) -> np.ndarray:
    """The executed action under DART noise: clean + N(0, noise_std), clipped to [-1, 1]."""
    action = np.asarray(action, dtype=np.float64)
    if noise_std <= 0:
        return np.clip(action, -1.0, 1.0)
    return np.clip(action + rng.normal(0.0, noise_std, size=action.shape), -1.0, 1.0)


class ActionSource(Protocol):
    """What a rollout needs from an expert (``pipeline.sim.experts.Expert``)."""

    def act(self) -> np.ndarray: ...

    @property
    def finished(self) -> bool: ...


def model_layout(env) -> tuple[np.ndarray, np.ndarray]:
    """The model's body positions and quaternions (copies).  LIBERO's reset writes fixture poses,
    sampled at random within their regions, into ``model.body_pos/body_quat``: two envs of one
    task (or two resets of one env) differ there by ~1 cm even at the same sim state."""
    model = env.sim.model
    return np.array(model.body_pos, dtype=np.float64), np.array(model.body_quat, dtype=np.float64)


def apply_model_layout(env, body_pos: np.ndarray, body_quat: np.ndarray) -> None:
    """Give ``env``'s model the body poses of another (same task) env, e.g. the one that recorded."""
    model = env.sim.model
    if model.body_pos.shape != np.shape(body_pos) or model.body_quat.shape != np.shape(body_quat):
        raise ValidationError(
            f"{env.task.name}: model has body_pos {model.body_pos.shape}, body_quat {model.body_quat.shape}; "
            f"got {np.shape(body_pos)}, {np.shape(body_quat)}"
        )
    model.body_pos[:] = body_pos
    model.body_quat[:] = body_quat
    env.sim.forward()


def run_rollout(
    env,
    init_state_index: int,
    make_actor: Callable[[Any], ActionSource],
    step_cap: int,
    dart_noise_std: float,
    noise_rng: np.random.Generator,
) -> Rollout:
    """Reset ``env`` (a ``LiberoEnv``) to an init state and let an actor act until it finishes or
    ``step_cap`` actions have been taken, recording the state before every action."""
    env.reset(init_state_index)
    body_pos, body_quat = model_layout(env)
    actor = make_actor(env)
    states, actions, executed = [], [], []
    success_step: int | None = None
    success = False
    for t in range(step_cap):
        states.append(env.get_sim_state())
        clean = np.asarray(actor.act(), dtype=np.float64).reshape(-1)
        if clean.shape != (7,) or not np.all(np.isfinite(clean)):
            raise ValidationError(f"{env.task.name}: expert action at step {t} must be 7 finite numbers; got {clean}")
        taken = dart_perturb(clean, dart_noise_std, noise_rng)
        env.step(taken)
        actions.append(clean)
        executed.append(taken)
        success = env.success()
        if success and success_step is None:
            success_step = t
        if actor.finished:
            break
    return Rollout(
        states=np.asarray(states),
        actions=np.asarray(actions),
        executed_actions=np.asarray(executed),
        success=success,
        success_step=success_step,
        finished=bool(actor.finished),
        model_body_pos=body_pos,
        model_body_quat=body_quat,
    )


def render_states(env, states: np.ndarray, progress: bool = False) -> dict[str, np.ndarray]:
    """Observations of a camera env (a ``LiberoEnv``) at each sim state: images and low-dim obs."""
    keys = ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "ee_pos", "ee_ori")
    out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for state in tqdm(states, desc="render", unit="step", disable=not progress, leave=False):
        obs = env.set_sim_state(state)
        for k in keys:
            out[k].append(getattr(obs, k))
    return {k: np.stack(v) for k, v in out.items()}


class DemoRecorder:
    """Records demos of one task; keeps its two envs (no cameras / cameras) alive across demos."""

    def __init__(self, suite: str, task: int | str, cfg: RunConfig) -> None:
        self.task: TaskInfo = get_task(suite, task)
        self.cfg = cfg
        self.step_cap = cfg.env.step_cap(suite)
        self._sim_env = None
        self._render_env = None

    def _env(self, cameras: bool) -> LiberoEnv:
        return LiberoEnv.from_env_config(self.task.suite, self.task.index, self.cfg.env, cameras=cameras)

    @property
    def sim_env(self):
        if self._sim_env is None:
            self._sim_env = self._env(cameras=False)
        return self._sim_env

    @property
    def render_env(self):
        if self._render_env is None:
            self._render_env = self._env(cameras=True)
        return self._render_env

    def _noise(self, dart_noise_std: float | None) -> float:
        """An explicit DART noise std, else the config's."""
        return self.cfg.demos.dart_noise_std if dart_noise_std is None else dart_noise_std

    def rollout(self, init_state_index: int, seed: int, dart_noise_std: float | None = None) -> Rollout:
        """Pass 1: the expert in the camera-less env (no images), under ``dart_noise_std``
        (default: the config's)."""
        get_init_state(self.task, init_state_index)  # fail fast on a bad index, before any env
        expert_ss, noise_ss = np.random.SeedSequence(seed).spawn(2)
        expert_rng = np.random.default_rng(expert_ss)
        return run_rollout(
            self.sim_env,
            init_state_index,
            lambda env: make_expert(env, expert_rng, self.cfg.demos, max_steps=self.step_cap),
            self.step_cap,
            self._noise(dart_noise_std),
            np.random.default_rng(noise_ss),
        )

    def to_demo(self, rollout: Rollout, init_state_index: int, seed: int | None,
                dart_noise_std: float | None = None) -> Demo:
        """Pass 2: render both cameras (and the low-dim obs) from the recorded states."""
        # A reset first: robosuite hides the gripper's visualisation sites only in reset(), so an
        # env that never was reset renders a green/red marker line no live rollout ever shows.
        # Then the recording env's fixture layout, which this reset re-sampled differently.
        self.render_env.reset(init_state_index)
        if rollout.model_body_pos is not None:
            apply_model_layout(self.render_env, rollout.model_body_pos, rollout.model_body_quat)
        obs = render_states(self.render_env, rollout.states)
        return Demo(
            **obs,
            actions=rollout.actions,
            states=rollout.states,
            executed_actions=rollout.executed_actions,
            language=self.task.language,
            suite=self.task.suite,
            task_name=self.task.name,
            init_state_index=init_state_index,
            expert_seed=seed,
            dart_noise_std=self._noise(dart_noise_std),
            model_body_pos=rollout.model_body_pos,
            model_body_quat=rollout.model_body_quat,
        )

    def record(self, init_state_index: int, seed: int) -> tuple[Demo | None, Rollout]:
        """One demo from an init state, or None (with the rollout saying why) if the expert failed.

        Under DART noise an expert that failed gets the same init state and seed once more without
        noise (``rollout_with_clean_fallback``); such a demo records ``dart_noise_std = 0``."""
        rollout, noise = rollout_with_clean_fallback(
            lambda std: self.rollout(init_state_index, seed, std), self.cfg.demos.dart_noise_std
        )
        if not rollout.kept:
            return None, rollout
        return self.to_demo(rollout, init_state_index, seed, noise), rollout

    def close(self) -> None:
        for env in (self._sim_env, self._render_env):
            if env is not None:
                env.close()
        self._sim_env = self._render_env = None

    def __enter__(self) -> "DemoRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def rollout_with_clean_fallback(run: Callable[[float], Rollout], dart_noise_std: float) -> tuple[Rollout, float]:
    """The expert's rollout under ``dart_noise_std`` and the noise it was recorded with; if the
    noisy rollout failed, the clean one (noise 0) when that succeeds.

    Why: DART noise (std 0.1 of the action range, ~5 mm a step) is harmless to the pick-and-place
    experts (30/30 demos per libero_object task) but pushes the drawer experts, whose approach
    tolerances are 6-8 mm, off the handle on every init state measured (libero_goal 0: 100% clean,
    0% noisy; docs/experts.md).  Without the fallback DART would leave such tasks with no demos;
    with it they keep clean ones and every demo says which it is."""
    rollout = run(dart_noise_std)
    if rollout.kept or dart_noise_std <= 0:
        return rollout, dart_noise_std
    clean = run(0.0)
    return (clean, 0.0) if clean.kept else (rollout, dart_noise_std)


def record_demo(suite: str, task: int | str, init_state_index: int, cfg: RunConfig, seed: int) -> Demo | None:
    """One demo (both cameras rendered) or None if the expert failed on this init state."""
    with DemoRecorder(suite, task, cfg) as recorder:
        demo, _ = recorder.record(init_state_index, seed)
        return demo
