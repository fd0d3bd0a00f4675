"""Closed-loop policy step cost: ``PolicyRunner.act`` per step, against the same call with the
per-step ``eval()`` / ``train()`` walk it used to make, side by side in one run (issue 20, item 3).

    .venv/bin/python benchmarks/policy_step.py [--steps 300] [--repeats 5]

The paper's policy (``PolicyConfig`` defaults, random weights, eval mode as rollouts load it) on
random embeddings of EfficientNet-Lite0's width, one torch thread, as a rollout worker runs.  The
two arms take turns in blocks of ``--steps`` steps, ``--repeats`` times, so load changes reach
both; each block starts a new episode (``reset``).  Prints ms per step (median over blocks) of
each arm and what the walk cost.  No simulator: divide the saving by a closed-loop step
(docs/experts.md, "Render profiles") for its share.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from models.policy import BCTransformerPolicy, PolicyRunner  # noqa: E402
from pipeline.core.config import PolicyConfig  # noqa: E402

#: EfficientNet-Lite0's embedding width and MiniLM's (the default encoders).
IMAGE_DIM, LANGUAGE_DIM = 1280, 384


def block(runner: PolicyRunner, rng: np.random.Generator, steps: int, walk: bool) -> float:
    """ms per step over one episode of ``steps`` steps; ``walk`` adds the old per-step mode walk."""
    runner.reset()
    inputs = [(rng.random(IMAGE_DIM, dtype=np.float32), rng.random(IMAGE_DIM, dtype=np.float32),
               rng.standard_normal(7), rng.random(2), rng.standard_normal(3), rng.standard_normal(3))
              for _ in range(steps)]
    start = time.perf_counter()
    for av, wr, joints, grip, pos, ori in inputs:
        if walk:  # what every act() did before: eval() on entry, train(False) on exit
            runner.policy.eval()
        runner.act(av, wr, joints, grip, pos, ori)
        if walk:
            runner.policy.train(False)
    return 1e3 * (time.perf_counter() - start) / steps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300, help="steps per block (one episode)")
    parser.add_argument("--repeats", type=int, default=5, help="blocks per arm")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        parser.error("--steps and --repeats must be >= 1")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = PolicyConfig()
    policy = BCTransformerPolicy(cfg, agentview_dim=IMAGE_DIM, eye_in_hand_dim=IMAGE_DIM).eval()
    runner = PolicyRunner(policy, np.zeros(LANGUAGE_DIM, np.float32), rng=0)
    rng = np.random.default_rng(0)
    block(runner, rng, 20, walk=False)  # warm-up
    times: dict[bool, list[float]] = {False: [], True: []}
    for r in range(args.repeats):
        for walk in ((False, True) if r % 2 == 0 else (True, False)):
            times[walk].append(block(runner, rng, args.steps, walk))
    now, before = float(np.median(times[False])), float(np.median(times[True]))
    modules = sum(1 for _ in policy.modules())
    print(f"policy: {modules} modules, history {runner.history}, {args.repeats} x {args.steps} steps per arm, "
          f"load {os.getloadavg()[0]:.1f}")
    print(f"act() now:                      {now:6.2f} ms/step")
    print(f"act() with the eval/train walk: {before:6.2f} ms/step")
    print(f"the walk cost {before - now:.2f} ms a step ({before / now:.2f}x the step now)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
