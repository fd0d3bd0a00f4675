"""Success table of the scripted experts over package init states (no cameras).

    .venv/bin/python benchmarks/expert_success.py --suite libero_object --inits 0-9 --workers 2 \
        --out docs/expert_success_object.md

Per task: success rate, mean and max episode length (steps including the post-success phase)
against the suite's step cap (``EnvConfig.step_cap``).  An episode succeeds when the expert
reports success and the env's own goal check holds at its last step.  Episodes run through the
demo generator's loop with DART noise of ``--dart-noise`` on the executed actions (default:
``DemoConfig.dart_noise_std``, what generation records with; ``--dart-noise 0``: the clean
expert).  ``--json`` also writes the per-episode records.  At most 2 worker processes (one env
per task per process).

A table after some tasks were re-run at a later commit, from record files only:

    .venv/bin/python benchmarks/expert_success.py --suite libero_90 --inits 0-9 --dart-noise 0 \
        --records results/experts/libero_90_inits0-9_v4.jsonl --tabulate-only \
        --overlay RERUN.jsonl [--overlay ...] --merged-records MERGED.jsonl --out TABLE.md
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from pipeline.core.config import DemoConfig, EnvConfig  # noqa: E402
from pipeline.demos.record import run_rollout  # noqa: E402
from pipeline.sim.envs import LiberoEnv  # noqa: E402
from pipeline.sim.experts import make_expert  # noqa: E402
from pipeline.sim.suites import check_suite, known_suites, list_tasks  # noqa: E402

#: ``dart_noise_std`` of records written before records carried it: those runs were all clean.
LEGACY_RECORD_DART_NOISE_STD = 0.0


@dataclass
class EpisodeRecord:
    suite: str
    task: int
    task_name: str
    init_state: int
    success: bool
    length: int
    first_success_step: int | None
    seconds: float
    expert: str
    #: std of the DART noise on the executed actions (0: the clean expert)
    dart_noise_std: float


def parse_range(text: str) -> list[int]:
    """'0-9' -> [0..9]; '1,4,7' -> [1, 4, 7]; '3' -> [3]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def run_task(job: tuple[str, int, list[int], int, float]) -> list[EpisodeRecord]:
    """All requested init states of one task in one bare env (no cameras).

    Episodes go through ``pipeline.demos.record.run_rollout``, the loop demo generation runs (step cap,
    DART noise on the executed action), so a DART setting measured here is the one
    ``lifelong generate --dart-noise`` records with."""
    suite, task, inits, seed, dart_noise_std = job
    env_cfg, demo_cfg = EnvConfig(), DemoConfig()
    cap = env_cfg.step_cap(suite)
    env = LiberoEnv(suite, task, cameras=False, settle_steps=env_cfg.settle_steps)
    records = []
    for init in inits:
        t0 = time.time()
        experts = []

        def make_actor(live_env, init=init):
            experts.append(make_expert(live_env, np.random.default_rng([seed, task, init]), demo_cfg, max_steps=cap))
            return experts[-1]

        rollout = run_rollout(env, init, make_actor, cap, dart_noise_std, np.random.default_rng([seed, task, init, 1]))
        expert = experts[-1]
        ok = bool(getattr(expert, "succeeded", True)) and rollout.kept
        first = None if rollout.success_step is None else rollout.success_step + 1
        records.append(
            EpisodeRecord(suite, task, env.task.name, init, ok, len(rollout.actions), first, time.time() - t0,
                          type(expert).__name__, dart_noise_std)
        )
    env.close()
    return records


def read_records(path: Path) -> list[EpisodeRecord]:
    """The episode records of a JSON-lines file (records without ``dart_noise_std`` were clean runs)."""
    records = []
    for line in path.read_text().splitlines():
        if line.strip():
            fields = json.loads(line)
            fields.setdefault("dart_noise_std", LEGACY_RECORD_DART_NOISE_STD)
            records.append(EpisodeRecord(**fields))
    return records


def summarise(records: list[EpisodeRecord]) -> list[dict]:
    env_cfg = EnvConfig()
    rows = []
    order = known_suites()
    keys = sorted({(r.suite, r.task) for r in records}, key=lambda k: (order.index(k[0]), k[1]))
    for suite, task in keys:
        rs = [r for r in records if r.suite == suite and r.task == task]
        lengths = [r.length for r in rs if r.success]
        rows.append(
            dict(
                suite=suite,
                task=task,
                name=rs[0].task_name,
                n=len(rs),
                success_rate=sum(r.success for r in rs) / len(rs),
                mean_length=float(np.mean(lengths)) if lengths else float("nan"),
                max_length=int(max(lengths)) if lengths else 0,
                cap=env_cfg.step_cap(suite),
                failed_inits=[r.init_state for r in rs if not r.success],
                seconds_per_episode=float(np.mean([r.seconds for r in rs])),
            )
        )
    return rows


def failed_cell(failed: list[int], limit: int = 10) -> str:
    """The failed init states, listed when few, counted when many (the JSON keeps them all)."""
    if not failed:
        return ""
    return str(failed) if len(failed) <= limit else f"{len(failed)} inits"


def markdown_table(rows: list[dict]) -> str:
    lines = [
        "| suite | task | name | inits | success | mean len | max len | cap | failed inits |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['suite']} | {r['task']} | {r['name']} | {r['n']} | {100 * r['success_rate']:.0f}% | "
            f"{r['mean_length']:.0f} | {r['max_length']} | {r['cap']} | {failed_cell(r['failed_inits'])} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", action="append", required=True, type=check_suite,
                    help="repeatable; a paper suite or any installed LIBERO benchmark (`lifelong suites`)")
    ap.add_argument("--tasks", default=None, help="task indices, e.g. '0-9' or '1,2,4' (default: all)")
    ap.add_argument("--inits", default="0-9", help="init-state indices, e.g. '0-49'")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dart-noise", type=float, default=DemoConfig().dart_noise_std,
                    help="std of DART noise on the executed actions (as `lifelong generate --dart-noise`; "
                    f"default: DemoConfig.dart_noise_std = {DemoConfig().dart_noise_std}, what generation "
                    "uses; 0: the clean expert)")
    ap.add_argument("--out", default=None, help="write the markdown table here")
    ap.add_argument("--json", default=None, help="write per-episode records here")
    ap.add_argument(
        "--records",
        default=None,
        help="JSON-lines file of per-episode records, appended after every task; a rerun skips the "
        "(suite, task, init) episodes already in it and tabulates them all (resumable long runs)",
    )
    ap.add_argument("--tabulate-only", action="store_true", help="run no episodes: tabulate what --records holds")
    ap.add_argument("--overlay", action="append", default=[], metavar="JSONL",
                    help="with --tabulate-only, repeatable: records whose episodes replace those of --records "
                    "with the same (suite, task, init state), in the order given (tasks re-run after a change)")
    ap.add_argument("--merged-records", default=None, metavar="JSONL",
                    help="with --overlay: write the tabulated records, merged, here (JSON lines)")
    args = ap.parse_args(argv)
    if args.tabulate_only and not args.records:
        ap.error("--tabulate-only needs --records")
    if args.overlay and not args.tabulate_only:
        ap.error("--overlay needs --tabulate-only (it merges record files; it runs nothing)")
    if args.merged_records and not args.overlay:
        ap.error("--merged-records needs --overlay")
    for path in args.overlay:
        if not Path(path).exists():
            ap.error(f"--overlay {path}: no such file")
    workers = max(1, min(2, args.workers))
    inits = parse_range(args.inits)
    selected: list[tuple[str, int]] = []
    for suite in args.suite:
        n = len(list_tasks(suite))
        selected += [(suite, t) for t in (parse_range(args.tasks) if args.tasks else range(n)) if t < n]
    records: list[EpisodeRecord] = []
    if args.records and Path(args.records).exists():
        records = read_records(Path(args.records))
    for path in args.overlay:
        newer = read_records(Path(path))
        keys = {(r.suite, r.task, r.init_state, r.dart_noise_std) for r in newer}
        records = [r for r in records if (r.suite, r.task, r.init_state, r.dart_noise_std) not in keys] + newer
    # Records of another noise setting are neither done nor tabulated: one records file can hold both.
    records = [r for r in records if r.dart_noise_std == args.dart_noise]
    done = {(r.suite, r.task, r.init_state) for r in records}
    wanted = set(selected)
    records = [r for r in records if (r.suite, r.task) in wanted and r.init_state in inits]
    jobs = [] if args.tabulate_only else [
        (suite, t, todo, args.seed, args.dart_noise) for suite, t in selected if (todo := [i for i in inits if (suite, t, i) not in done])
    ]

    def keep(res: list[EpisodeRecord]) -> None:
        records.extend(res)
        if args.records:
            with open(args.records, "a") as fh:
                fh.writelines(json.dumps(asdict(r)) + "\n" for r in res)
        r = summarise(res)[0]
        tqdm.write(f"{r['suite']}/{r['task']} {r['name']}: {100 * r['success_rate']:.0f}% mean {r['mean_length']:.0f}")

    t0 = time.time()
    with mp.get_context("spawn").Pool(workers) if workers > 1 else contextlib.nullcontext() as pool:
        results = pool.imap_unordered(run_task, jobs) if pool is not None else map(run_task, jobs)
        for res in tqdm(results, total=len(jobs), desc="tasks"):
            keep(res)
    rows = summarise(records)
    table = markdown_table(rows)
    if args.dart_noise:
        table = f"DART noise std {args.dart_noise} on the executed actions.\n\n{table}"
    print(table)
    if args.tabulate_only:
        print(f"{len(records)} episodes tabulated from {args.records}" + "".join(f" + {p}" for p in args.overlay))
    else:
        print(f"{len(records)} episodes in {time.time() - t0:.0f} s with {workers} worker(s)")
    if args.merged_records:
        Path(args.merged_records).write_text("".join(json.dumps(asdict(r)) + "\n" for r in records))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        cmd = "python benchmarks/expert_success.py " + " ".join(argv if argv is not None else sys.argv[1:])
        Path(args.out).write_text(f"Command: `{cmd}`\n\n{table}\n")
    if args.json:
        Path(args.json).write_text(json.dumps([asdict(r) for r in records], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
