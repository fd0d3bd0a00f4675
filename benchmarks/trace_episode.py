"""Trace one closed-loop episode of a policy checkpoint: hand, goal object and gripper per step.

    .venv/bin/python benchmarks/trace_episode.py runs/levers/runs/base/task1/seed1-epochs30/checkpoints/stage_00.pt \\
        --suite libero_object --task 1 --init 30 --every 5

Prints, every ``--every`` steps: the end-effector position, the position of the first goal
predicate's subject (the object to move), their distance, the gripper label the policy emitted,
the finger opening and the translation part of the action.  It answers "where does the policy go
wrong" (closing too high, missing the target, stalling) before any lever is tried.  The episode
is `pipeline.lifelong.episode.run_episode_in_process` itself (same encoder, runner, step cap, sampling
seed; deployment init states), observed through its ``on_step`` hook.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pipeline.core.config import RunConfig  # noqa: E402
from pipeline.lifelong.episode import PolicySource, run_episode_in_process  # noqa: E402
from pipeline.lifelong.rollout import assert_deploy_init_states, describe_language, episode_jobs  # noqa: E402
from pipeline.sim.experts.goals import goal_of  # noqa: E402
from pipeline.sim.render_profile import profile_from_id, split_embedding_source_id  # noqa: E402
from pipeline.sim.suites import get_task  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, required=True)
    ap.add_argument("--init", type=int, default=30, help="deployment init state")
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--steps", type=int, default=None, help="stop after this many steps (default: the step cap)")
    args = ap.parse_args(argv)

    torch.set_num_threads(1)
    cfg = RunConfig(suite=args.suite)
    # render under the profile the checkpoint's frames were drawn with (rollouts refuse another)
    image_id = torch.load(args.checkpoint, map_location="cpu", weights_only=False).get("image_encoder_id")
    if image_id is not None:
        cfg.env.render_profile = profile_from_id(split_embedding_source_id(image_id)[1])
    if args.steps:
        cfg.env.step_caps[args.suite] = args.steps
    assert_deploy_init_states([args.init], cfg, f"{args.suite}/{args.task}")
    info = get_task(args.suite, args.task)
    (job,) = episode_jobs(PolicySource.from_path(args.checkpoint), args.suite, args.task, [args.init],
                          describe_language(info.language), cfg)
    body: list[int] = []

    def show(step: int, env, obs, action: np.ndarray) -> None:
        if not body:
            subject = goal_of(env)[0].subject
            body.append(env.raw.env.obj_body_id[subject])
            print(f"{info.name}, init {args.init}; goal object {subject}")
        if step % args.every == 0:
            obj = env.sim.data.body_xpos[body[0]]
            print(
                f"{step:4d} ee {np.round(obs.ee_pos, 3)} obj {np.round(obj, 3)} "
                f"dist {np.linalg.norm(obs.ee_pos - obj):.3f} grip_label {action[6]:+.2f} "
                f"opening {obs.gripper_states[0] - obs.gripper_states[1]:.3f} move {np.round(action[:3], 2)}",
                flush=True,
            )

    result = run_episode_in_process(job, on_step=show)
    print(f"success at step {result.length - 1}" if result.success else f"no success in {result.length} steps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
