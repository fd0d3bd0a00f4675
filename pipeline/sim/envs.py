"""The one adapter over LIBERO's simulator: build a task's env, reset to a package init state, step.

``LiberoEnv(suite, task)`` wraps LIBERO's ``ControlEnv`` (``OffScreenRenderEnv`` when cameras are on)
with the settings this project uses everywhere:

- 128x128 ``agentview`` and ``robot0_eye_in_hand`` cameras (``cameras=False`` builds the env without
  an offscreen renderer: ~10x faster steps, for experts that plan from privileged state; their
  observations are rendered later by replaying recorded sim states through ``set_sim_state``).
- the render profile (``pipeline.sim.render_profile``: the package's meshes, or visual-only meshes
  simplified to a triangle budget, ~2x faster on the CPU; pixels only, physics is the same);
- MSAA samples of the offscreen renderer (``mujoco`` model ``vis.quality.offsamples``), shadows and
  reflections are configurable (``benchmarks/render_settings.py`` measures what they cost);
- the CPU renderer's rasterizer threads (``pipeline.sim.render_threads``: one value per process,
  None = Mesa's default, 0 = draw on the calling thread; pixels are the same under any count).
- ``reset(i)`` = LIBERO's own evaluation recipe (``env.reset()`` then ``set_init_state``) followed
  by ``settle_steps`` zero actions (gripper open), because the package's init states are off
  equilibrium (objects float or sink a few cm and settle within ~4 steps).
- The model is built once per env (``hard_reset=False``): LIBERO's init states set every joint, so
  rebuilding the model on each reset (robosuite's default) only costs ~2 s.  The env never reports
  ``done`` (``ignore_done=True``); episode step caps are the caller's (``EnvConfig.step_cap``).
- Several camera envs in one process each own a GL context; MuJoCo renders into whichever is
  current, so every render goes through ``_make_current`` first.

Images come out exactly as the renderer returns them (upside down, LIBERO's dataset orientation);
``to_upright`` is the only place that flips them.
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import io
import logging
import weakref
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from pipeline.core.config import EnvConfig
from pipeline.core.errors import ValidationError
from pipeline.core.modes import RenderProfile, parse_mode
from pipeline.sim.render_profile import LOWPOLY_MAX_FACES, upload_lowpoly_meshes
from pipeline.sim.render_threads import apply_render_threads
from pipeline.sim.suites import TaskInfo, get_init_state, get_task

#: Camera names of LIBERO's datasets, in the order (agentview, eye-in-hand).
CAMERA_NAMES: tuple[str, str] = ("agentview", "robot0_eye_in_hand")
ACTION_DIM = 7
#: The zero action used for settling: no motion, gripper open (LIBERO's evaluation "dummy" action).
SETTLE_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)


class _DropRobosuiteNoise(logging.Filter):
    """robosuite warns about a missing private macro file on every import; it is harmless."""

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        return not ("macro file" in msg or "setup_macros.py" in msg)


def _import_libero():
    """Import LIBERO's env classes with offscreen GL set and robosuite's import noise filtered."""
    logging.getLogger("robosuite_logs").addFilter(_DropRobosuiteNoise())
    with contextlib.redirect_stdout(io.StringIO()):
        # local: LIBERO's env classes import robosuite (seconds), which only building an env needs
        from libero.libero.envs.env_wrapper import ControlEnv, OffScreenRenderEnv
    return ControlEnv, OffScreenRenderEnv


@dataclass
class Observation:
    agentview_rgb: np.ndarray | None  #: (H, W, 3) uint8, raw env orientation; None without cameras
    eye_in_hand_rgb: np.ndarray | None
    joint_states: np.ndarray  #: (7,)
    gripper_states: np.ndarray  #: (2,)
    ee_pos: np.ndarray  #: (3,)
    ee_ori: np.ndarray  #: (3,) axis-angle of the end-effector quaternion


def quat_xyzw_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """robosuite's (x, y, z, w) quaternion -> axis * angle (3,), angle in [0, pi]."""
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q)
    if q[3] < 0:  # q and -q are the same rotation; pick the one with angle <= pi
        q = -q
    sin_half = np.linalg.norm(q[:3])
    if sin_half < 1e-12:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(sin_half, q[3])
    return q[:3] / sin_half * angle


def observation_from_dict(obs: dict[str, Any], cameras: bool) -> Observation:
    """Our Observation from a robosuite observation dict (copies, so later steps cannot alias it)."""
    return Observation(
        agentview_rgb=np.array(obs["agentview_image"], dtype=np.uint8) if cameras else None,
        eye_in_hand_rgb=np.array(obs["robot0_eye_in_hand_image"], dtype=np.uint8) if cameras else None,
        joint_states=np.array(obs["robot0_joint_pos"], dtype=np.float64),
        gripper_states=np.array(obs["robot0_gripper_qpos"], dtype=np.float64),
        ee_pos=np.array(obs["robot0_eef_pos"], dtype=np.float64),
        ee_ori=quat_xyzw_to_axis_angle(obs["robot0_eef_quat"]),
    )


def to_upright(images: np.ndarray) -> np.ndarray:
    """(..., H, W, 3) raw env images -> upright (flipped along both image axes)."""
    images = np.asarray(images)
    if images.ndim < 3 or images.shape[-1] != 3:
        raise ValidationError(f"to_upright expects (..., H, W, 3) images; got shape {images.shape}")
    return images[..., ::-1, ::-1, :]


_OPEN_ENVS: "weakref.WeakSet[LiberoEnv]" = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_open_envs() -> None:
    # Closing explicitly (with the right GL context current) avoids EGL tracebacks at exit.
    for env in list(_OPEN_ENVS):
        env.close()


def _register_atexit_close() -> None:
    """Register the exit-time close after robosuite's ``eglTerminate`` (atexit runs LIFO)."""
    global _ATEXIT_REGISTERED
    if not _ATEXIT_REGISTERED:
        atexit.register(_close_open_envs)
        _ATEXIT_REGISTERED = True


class _SubstepSkips:
    """Skips two pieces of robosuite's per-substep work that change nothing.

    robosuite's step loop runs, at each of a control step's 25 physics substeps, ``sim.forward()``,
    the action, ``sim.step()`` and ``_update_observables()``.

    - The OSC controller's ``update`` (from ``set_goal`` / ``run_controller``) runs
      ``sim.forward()`` again before anything has moved (libero_pro's
      ``_modern_controller_update``).  ``mj_forward`` is a function of the state, and the
      controller reads only kinematics, velocities, Jacobians and the mass matrix, so the repeat
      recomputes the same numbers.  ``sim.forward`` is wrapped to note the qpos / qvel it ran on;
      a controller update that finds them unchanged runs with ``sim.forward`` a no-op.  Any state
      change in between (a reset, ``set_state``) makes the update forward as before.
    - ``_update_observables()`` loops over every observable, and a disabled one does nothing.
      ``LiberoEnv`` keeps them all disabled while stepping (``_observe`` samples them itself, with
      ``force``), so an unforced call is skipped while ``observables_on`` is False.

    Sim states stay bit-identical (tested on whole expert episodes)."""

    def __init__(self, sim) -> None:
        self.sim = sim
        self._forward = sim.forward
        self._qpos: np.ndarray | None = None
        self._qvel: np.ndarray | None = None
        self._skip = False
        self.skipped = 0  #: forwards skipped so far
        self.observables_on = False  #: set by ``LiberoEnv._set_observables_enabled``

    def forward(self) -> None:
        if self._skip:
            self.skipped += 1
            return
        self._forward()
        data = self.sim.data
        self._qpos, self._qvel = data.qpos.copy(), data.qvel.copy()

    def fresh(self) -> bool:
        data = self.sim.data
        return (self._qpos is not None and np.array_equal(data.qpos, self._qpos)
                and np.array_equal(data.qvel, self._qvel))

    def wrap_update(self, controller) -> None:
        """Replace ``controller.update`` (on the instance) by one that skips a repeated forward."""
        update = type(controller).update

        def skipping_update(force: bool = False) -> None:
            if (controller.new_update or force) and self.fresh():
                self._skip = True
                try:
                    return update(controller, force)
                finally:
                    self._skip = False
            return update(controller, force)

        skipping_update.skips_repeated_forward = True
        controller.update = skipping_update

    def wrap_observables(self, raw_env) -> None:
        """Replace ``raw_env._update_observables`` (on the instance) by one that skips unforced
        calls while every observable is disabled."""
        update = type(raw_env)._update_observables

        def skipping_update(force: bool = False) -> None:
            if force or self.observables_on:
                update(raw_env, force)

        raw_env._update_observables = skipping_update

    @classmethod
    def install(cls, raw_env) -> "_SubstepSkips":
        """Install on ``raw_env``'s sim, arm controllers and observables (idempotent: a reset that
        rebuilt a controller gets it again)."""
        sim = raw_env.sim
        skips = getattr(sim.forward, "__self__", None)
        if not isinstance(skips, cls):
            skips = cls(sim)
            sim.forward = skips.forward
            skips.wrap_observables(raw_env)
        for robot in raw_env.robots:
            controller = getattr(robot, "controller", None)
            if controller is not None and not getattr(controller.update, "skips_repeated_forward", False):
                skips.wrap_update(controller)
        return skips


def fixture_layout_seed(task: TaskInfo, init_state_index: int) -> int:
    """The seed of the fixture layout LIBERO samples at every reset, fixed per (task, init state).

    LIBERO's ``_reset_internal`` places the fixtures (cabinets, stoves, racks) with placement
    samplers that draw from numpy's *global* RNG and writes them into the model, not the sim
    state, so an init state alone does not fix where they stand (they move ~1 cm between resets).
    Seeding that draw from the task and init-state index makes ``reset(i)`` reproducible across
    processes and runs, for demos and rollouts alike.
    """
    digest = hashlib.sha256(f"{task.suite}/{task.name}/{init_state_index}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


@contextlib.contextmanager
def _global_numpy_seed(seed: int):
    """Seed numpy's global RNG for a block and restore the caller's RNG state afterwards."""
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)


class LiberoEnv:
    """One LIBERO task's simulator with the project's camera, render and reset settings."""

    def __init__(
        self,
        suite: str,
        task: int | str,
        *,
        cameras: bool = True,
        camera_size: int = 128,
        msaa_samples: int | None = 0,
        settle_steps: int = 10,
        shadows: bool = True,
        reflections: bool = True,
        render_profile: RenderProfile | str = RenderProfile.FULL,
        skip_redundant_substep_work: bool = True,
        render_threads: int | None = None,
    ) -> None:
        self.task: TaskInfo = get_task(suite, task)
        self.render_profile = parse_mode(RenderProfile, render_profile, "render_profile")
        if camera_size <= 0:
            raise ValueError(f"camera_size must be positive; got {camera_size}")
        if msaa_samples is not None and msaa_samples < 0:
            raise ValueError(f"msaa_samples must be >= 0; got {msaa_samples}")
        if settle_steps < 0:
            raise ValueError(f"settle_steps must be >= 0; got {settle_steps}")
        self.cameras = cameras
        self.camera_size = camera_size
        self.settle_steps = settle_steps
        #: ``_SubstepSkips`` (after the first reset) or None when ``skip_redundant_substep_work`` is off
        self.substep_skips: _SubstepSkips | None = None
        self._skip_substep_work = skip_redundant_substep_work
        ControlEnv, OffScreenRenderEnv = _import_libero()
        kwargs = dict(
            bddl_file_name=self.task.bddl_file,
            camera_names=list(CAMERA_NAMES),
            camera_heights=camera_size,
            camera_widths=camera_size,
            hard_reset=False,
            ignore_done=True,
        )
        if cameras:
            apply_render_threads(render_threads)  # before the process's first GL display
        with contextlib.redirect_stdout(io.StringIO()):
            if cameras:
                self.raw = OffScreenRenderEnv(**kwargs)
            else:
                self.raw = ControlEnv(has_offscreen_renderer=False, use_camera_obs=False, **kwargs)
        self._closed = False
        #: What the lowpoly profile replaced (meshes, triangles before and after); None under "full".
        self.lowpoly_meshes: dict[str, int] | None = None
        if cameras:
            self._configure_renderer(msaa_samples, shadows, reflections)
            if self.render_profile is RenderProfile.LOWPOLY:
                self.lowpoly_meshes = upload_lowpoly_meshes(
                    self.raw.env.sim.model._model, self._render_context().con, LOWPOLY_MAX_FACES)
            _register_atexit_close()
        self._set_observables_enabled(False)
        _OPEN_ENVS.add(self)

    @staticmethod
    def settings(env_cfg: EnvConfig) -> dict[str, Any]:
        """The keyword arguments of every setting of ``env_cfg`` that an env takes (the step caps
        and init-state lists are the caller's); also what tells two envs apart in a cache."""
        return dict(camera_size=env_cfg.camera_size, msaa_samples=env_cfg.render_msaa_samples,
                    settle_steps=env_cfg.settle_steps, render_profile=env_cfg.render_profile,
                    skip_redundant_substep_work=env_cfg.skip_redundant_substep_work,
                    render_threads=env_cfg.render_threads)

    @classmethod
    def from_env_config(cls, suite: str, task: int | str, env_cfg: EnvConfig, *, cameras: bool = True) -> "LiberoEnv":
        """The env of ``suite``/``task`` with ``LiberoEnv.settings(env_cfg)``."""
        return cls(suite, task, cameras=cameras, **cls.settings(env_cfg))

    # ---------------------------------------------------------------------------------------
    # Rendering set-up
    # ---------------------------------------------------------------------------------------

    def _render_context(self):
        return self.raw.env.sim._render_context_offscreen

    def _make_current(self) -> None:
        if self.cameras:
            self._render_context().gl_ctx.make_current()

    def _configure_renderer(self, msaa_samples: int | None, shadows: bool, reflections: bool) -> None:
        """``msaa_samples=None`` keeps the model's own setting (MuJoCo's default: 4 samples)."""
        ctx = self._render_context()
        ctx.gl_ctx.make_current()
        model = self.raw.env.sim.model._model
        self.msaa_samples = int(model.vis.quality.offsamples if msaa_samples is None else msaa_samples)
        if model.vis.quality.offsamples != self.msaa_samples:
            # The offscreen framebuffer's sample count is fixed when the MjrContext is made.
            model.vis.quality.offsamples = self.msaa_samples
            ctx.con.free()
            ctx._set_mujoco_context_and_buffers()
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(shadows)
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(reflections)

    # ---------------------------------------------------------------------------------------
    # Episode API
    # ---------------------------------------------------------------------------------------

    @property
    def sim(self):
        """The MuJoCo sim (robosuite ``MjSim``): privileged state for experts."""
        return self.raw.env.sim

    def _set_observables_enabled(self, enabled: bool) -> None:
        for observable in self.raw.env._observables.values():
            observable.set_enabled(enabled)
        if self.substep_skips is not None:
            self.substep_skips.observables_on = enabled

    def _observe(self) -> Observation:
        """Observe the current sim state exactly (all sensors and cameras sampled now).

        robosuite samples its observables at the first physics substep of each control step, so
        the observation ``env.step`` returns lags the state by almost a step.  We keep every
        observable disabled while stepping (which also skips their per-substep bookkeeping) and
        sample them once here, after a forward pass; ``set_sim_state`` goes through the same
        code, so replaying recorded states reproduces exactly what the policy saw.
        """
        env = self.raw.env
        self.sim.forward()  # the last substep leaves derived quantities (site poses) one substep stale
        self._make_current()
        self._set_observables_enabled(True)
        try:
            env._update_observables(force=True)
            obs = env._get_observations()
        finally:
            self._set_observables_enabled(False)
        return observation_from_dict(obs, self.cameras)

    def reset(self, init_state_index: int) -> Observation:
        """Set the package's init state ``init_state_index`` and settle with zero actions."""
        self._check_open()
        state = get_init_state(self.task, init_state_index)
        self._set_observables_enabled(False)
        with contextlib.redirect_stdout(io.StringIO()), _global_numpy_seed(
            fixture_layout_seed(self.task, init_state_index)
        ):
            self.raw.reset()
        if self._skip_substep_work:
            self.substep_skips = _SubstepSkips.install(self.raw.env)
        # The gripper's command integrator (PandaGripper.current_action) lives on the gripper
        # model, which only a hard reset rebuilds; zero it so a reset is history-free like one.
        for robot in self.raw.env.robots:
            gripper = getattr(robot, "gripper", None)
            if gripper is not None and hasattr(gripper, "current_action"):
                gripper.current_action = np.zeros_like(gripper.current_action)
        self.raw.set_init_state(state)
        for _ in range(self.settle_steps):
            self.raw.step(SETTLE_ACTION)
        return self._observe()

    def step(self, action: np.ndarray) -> Observation:
        """One 20 Hz control step with a 7-d OSC_POSE delta action (clipped to [-1, 1])."""
        self._check_open()
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (ACTION_DIM,):
            raise ValidationError(f"{self.task.name}: action must have {ACTION_DIM} entries; got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValidationError(f"{self.task.name}: action has NaN/inf entries: {action}")
        self.raw.step(np.clip(action, -1.0, 1.0))
        return self._observe()

    def success(self) -> bool:
        """The env's own goal predicate (LIBERO's ``_check_success`` over the BDDL goal)."""
        self._check_open()
        return bool(self.raw.check_success())

    def get_sim_state(self) -> np.ndarray:
        self._check_open()
        return np.array(self.raw.get_sim_state(), dtype=np.float64)

    def set_sim_state(self, state: np.ndarray) -> Observation:
        """Set a flattened MuJoCo state, forward, and observe (renders when cameras are on)."""
        self._check_open()
        state = np.asarray(state, dtype=np.float64)
        expected = self.raw.get_sim_state().shape
        if state.shape != expected:
            raise ValidationError(
                f"{self.task.suite}/{self.task.name}: sim state must have shape {expected}; got {state.shape}"
            )
        self.raw.set_state(state)
        return self._observe()  # it runs the forward pass

    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        _OPEN_ENVS.discard(self)
        self._make_current()
        with contextlib.suppress(Exception):
            self.raw.close()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"LiberoEnv for {self.task.suite}/{self.task.name} is closed")

    def __enter__(self) -> "LiberoEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"LiberoEnv({self.task.suite!r}, {self.task.name!r}, cameras={self.cameras})"
