"""Trace one closed-loop episode of a policy checkpoint: hand, goal object and gripper per step.

    .venv/bin/python benchmarks/trace_episode.py runs/levers/runs/base/task1/seed1/checkpoints/stage_00.pt \\
        --suite libero_object --task 1 --init 30 --every 5

Prints, every ``--every`` steps: the end-effector position, the position of the first goal
predicate's subject (the object to move), their distance, the gripper label the policy emitted,
the finger opening and the translation part of the action.  It answers "where does the policy go
wrong" (closing too high, missing the target, stalling) before any lever is tried.  The episode
is the one `pipeline.rollout` runs (same encoder, runner, step cap; deployment init states).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, required=True)
    ap.add_argument("--init", type=int, default=30, help="deployment init state")
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--steps", type=int, default=None, help="stop after this many steps (default: the step cap)")
    args = ap.parse_args(argv)

    import torch

    from models.policy import PolicyRunner
    from pipeline.checkpoint import load_policy
    from pipeline.config import RunConfig
    from pipeline.experts.goals import goal_of
    from pipeline.rollout import _state, assert_deploy_init_states, describe_language, encode_observation
    from pipeline.suites import get_task

    torch.set_num_threads(1)
    cfg = RunConfig(suite=args.suite)
    assert_deploy_init_states([args.init], cfg, f"{args.suite}/{args.task}")
    policy, _ = load_policy(args.checkpoint)
    policy.eval()
    state = _state(1)
    encoder = state.encoder(cfg)
    env = state.get_env(args.suite, args.task, cfg)
    info = get_task(args.suite, args.task)
    runner = PolicyRunner(policy, describe_language(info.language), inference=policy.cfg.inference, rng=0)
    obs = env.reset(args.init)
    subject = goal_of(env)[0].subject
    body = env.raw.env.obj_body_id[subject]
    print(f"{info.name}, init {args.init}; goal object {subject}")
    for step in range(args.steps or cfg.env.step_cap(args.suite)):
        agentview, wrist = encode_observation(encoder, obs)
        action = runner.act(agentview, wrist, obs.joint_states, obs.gripper_states, obs.ee_pos, obs.ee_ori)
        obs = env.step(action)
        obj = env.sim.data.body_xpos[body]
        if step % args.every == 0:
            print(
                f"{step:4d} ee {np.round(obs.ee_pos, 3)} obj {np.round(obj, 3)} "
                f"dist {np.linalg.norm(obs.ee_pos - obj):.3f} grip_label {action[6]:+.2f} "
                f"opening {obs.gripper_states[0] - obs.gripper_states[1]:.3f} move {np.round(action[:3], 2)}",
                flush=True,
            )
        if env.success():
            print(f"success at step {step}")
            return 0
    print("no success within the steps run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
