"""Success parity of a coded memory (issue 20 item 1): the same set-ups trained on a float32 store
and on its conversion to ``--dtype`` (``store.convert``), tested on the same deployment init states.

Set-ups (each trained twice, once per store, same config and seed):

- ``multitask``: the registered ``multitask`` algorithm on every demo of ``--store`` (one stage).
  With ``--float-run-dir`` the float32 arm is that finished run (e.g. the powered reference), which
  resumes instantly when its config matches.
- ``single``: one arrival stage's demos alone (``--single-stage S``: the protocol's task ``S``),
  trained for ``--single-epochs`` epochs (default: the multitask stage's gradient steps).

Each arm's final checkpoint plays ``--episodes`` episodes per task on the deployment init states
(cycled) through an episode cache, so reruns and runs that already played the float32 arm's
episodes (the reference's evaluation) do not play them again.  The table pairs the arms per init
state: successes with Wilson 95 % intervals per arm, and the paired difference coded - float32
with its 95 % interval, per set-up and pooled.  Everything is resumable with the same command.

    .venv/bin/python benchmarks/format_parity.py --protocol cpu_powered --suite libero_object \\
        --store data/cpu_powered/memory --dtype u5-sqrt --work runs/parity \\
        --float-run-dir runs/cpu_powered/libero_object/multitask/seed1 \\
        --episode-cache runs/cpu_powered/libero_object/review/episodes \\
        --json results/cpu_powered/libero_object/format_parity.json
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

from models.encoders import get_image_encoder  # noqa: E402
from pipeline.lifelong.episode import PolicySource, rollout_image_source_id  # noqa: E402
from pipeline.lifelong.episode_cache import EpisodeCache  # noqa: E402
from pipeline.lifelong.loop import run_lifelong  # noqa: E402
from pipeline.lifelong.rollout import RolloutPool, cycled, describe_language, episode_jobs  # noqa: E402
from pipeline.protocols import get_protocol  # noqa: E402
from pipeline.report.stats import paired_difference, scenario_paired_interval, wilson_interval  # noqa: E402
from pipeline.report.tables import markdown_table  # noqa: E402
from pipeline.sim.render_profile import profile_from_id, split_embedding_source_id  # noqa: E402
from pipeline.sim.suites import get_task  # noqa: E402
from store.convert import convert_store  # noqa: E402
from store.memory import MemoryStore  # noqa: E402

logger = logging.getLogger("benchmarks.format_parity")


def coded_copy(src: MemoryStore, uri: Path, dtype: str, demo_ids: list[str] | None, value_range) -> MemoryStore:
    """``src`` (or its ``demo_ids``) in ``dtype`` at ``uri``, converted on first use."""
    dst = MemoryStore.open(uri, dtype=dtype, n_aug=src.n_aug)
    want = set(demo_ids if demo_ids is not None else src.demo_ids())
    if set(dst.demo_ids()) != want:
        written = convert_store(src, dst, value_range=value_range, demo_ids=demo_ids)
        logger.info("converted %d demos of %s to %s at %s", written, src.uri, dtype, uri)
    return dst


def train_arm(cfg, store: MemoryStore, run_dir: Path) -> str:
    cfg = copy.deepcopy(cfg)
    cfg.run_dir = str(run_dir)
    cfg.store.dtype = store.dtype
    t0 = time.perf_counter()
    result = run_lifelong(cfg, store, progress=False)
    logger.info("%s: trained (%s) in %.0f s, final checkpoint %s", run_dir,
                "resumed" if result.resumed_from_stage is not None else "fresh", time.perf_counter() - t0,
                result.final_checkpoint)
    return str(result.final_checkpoint)


def play(pool: RolloutPool, checkpoint: str, cfg, tasks: list[int], episodes: int, image_encoder_id: str) -> dict:
    """task -> {init state: success} of ``checkpoint`` (through the pool's cache)."""
    source = PolicySource.from_path(checkpoint)
    jobs = []
    for task in tasks:
        info = get_task(cfg.suite, task)
        jobs += episode_jobs(source, cfg.suite, info.index, cycled(cfg.env.deploy_init_states, episodes),
                             describe_language(info.language), cfg, image_encoder_id)
    results = pool.run(jobs, progress=False, desc="parity")
    out: dict[int, dict[int, bool]] = {}
    for job, result in zip(jobs, results):
        out.setdefault(job.task, {})[job.init_state_index] = bool(result.success)
    return out


def summarise(setups: dict[str, dict], reference: str = "float32", other: str = "coded") -> str:
    """Markdown table: per set-up and task, each arm's successes and the paired ``other - reference``."""
    rows, pooled_f, pooled_c = [], [], []
    for name, setup in setups.items():
        for task in sorted(setup[reference], key=int):
            inits = sorted(setup[reference][task], key=int)
            f = [setup[reference][task][i] for i in inits]
            c = [setup[other][task][i] for i in inits]
            pooled_f += f
            pooled_c += c
            d = paired_difference(c, f)
            rows.append([name, str(task), f"{sum(f)}/{len(f)}", f"{sum(c)}/{len(c)}",
                         f"{100 * d['diff']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]"])
    d = paired_difference(pooled_c, pooled_f)
    n = len(pooled_f)
    fl, fh = wilson_interval(sum(pooled_f), n)
    cl, ch = wilson_interval(sum(pooled_c), n)
    rows.append(["**pooled**", "", f"{sum(pooled_f)}/{n} ({100 * fl:.0f}-{100 * fh:.0f} %)",
                 f"{sum(pooled_c)}/{n} ({100 * cl:.0f}-{100 * ch:.0f} %)",
                 f"**{100 * d['diff']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]** "
                 f"(discordant {d['b']} {other} only, {d['c']} {reference} only)"])
    return markdown_table(["set-up", "task", reference, other, f"{other} - {reference}, points (95 %)"], rows)


def add_parity_arguments(parser: argparse.ArgumentParser, store_help: str) -> None:
    """The arguments every parity benchmark shares (protocol, store, seeds, workers, cache, output)."""
    parser.add_argument("--protocol", default="cpu_powered")
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--store", default="data/cpu_powered/memory", help=store_help)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1],
                        help="training seeds: each arm is trained once per seed")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--episode-cache", type=Path, default=None, help="default: <work>/episodes")
    parser.add_argument("--json", type=Path, default=None)


def multitask_config(args: argparse.Namespace, seed: int):
    """The protocol's config as a parity arm trains it: the multitask algorithm, 2 torch threads."""
    cfg = get_protocol(args.protocol, args.suite)
    cfg.seed = seed
    cfg.train.algorithm = "multitask"
    cfg.train.num_threads = 2
    return cfg


def _as_seeds(setup: dict, seed: Any) -> dict:
    """A set-up record in the per-seed layout (files written before ``--seeds`` held one seed flat)."""
    if "seeds" in setup:
        return setup
    arm_keys = ("float32", "coded", "float_run_dir", "coded_run_dir")
    return {"seeds": {str(seed): {k: setup[k] for k in arm_keys if k in setup}},
            **{k: v for k, v in setup.items() if k not in arm_keys}}


#: What a results file's seeds must share to be pooled (files before render profiles were full).
SETTINGS_THAT_POOL = ("protocol", "suite", "store", "dtype", "render_profile")


def _settings_mismatch(recorded: dict, current: dict) -> list[str]:
    """The pooled settings on which a results file and this run differ ('name: recorded != now')."""
    defaults = {"render_profile": "full"}
    return [f"{key}: {recorded.get(key, defaults.get(key))!r} != {current[key]!r}" for key in SETTINGS_THAT_POOL
            if recorded and recorded.get(key, defaults.get(key)) != current[key]]


def _flat(arm: dict) -> tuple[list[bool], list[tuple[str, str]]]:
    keys = [(t, i) for t in sorted(arm, key=int) for i in sorted(arm[t], key=int)]
    return [bool(arm[t][i]) for t, i in keys], keys


def _diff_cell(d: dict) -> str:
    if d["low"] != d["low"]:  # nan: one seed has no interval over seeds
        return f"{100 * d['diff']:+.1f} [n/a]"
    return f"{100 * d['diff']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]"


def summarise_seeds(setups: dict[str, dict]) -> str:
    """Markdown tables of a several-seed parity run: one row per set-up and seed (each a pair of
    trainings, paired on init states), a pooled row per set-up and a per-task table over seeds.

    The pooled row gives two intervals.  Over pairs: all (seed, init state) pairs as if independent,
    which is conditional on these trainings.  Over seeds: a t interval of the per-seed differences,
    since two trainings that differ only in their inputs' last bits already differ by 15-20 points
    (docs/memory.md): the training seed is the unit a format's effect replicates over.
    """
    rows, task_rows = [], []
    for name, setup in setups.items():
        pooled_f, pooled_c, per_seed, by_task = [], [], [], {}
        for seed in sorted(setup["seeds"], key=int):
            arms = setup["seeds"][seed]
            f, keys = _flat(arms["float32"])
            c = [bool(arms["coded"][t][i]) for t, i in keys]
            d = paired_difference(c, f)
            per_seed.append(d["diff"])
            pooled_f += f
            pooled_c += c
            for (t, _), fv, cv in zip(keys, f, c):
                by_task.setdefault(t, ([], []))[0].append(fv)
                by_task[t][1].append(cv)
            rows.append([name, str(seed), f"{sum(f)}/{len(f)}", f"{sum(c)}/{len(c)}", _diff_cell(d),
                         f"{d['b']} / {d['c']}"])
        n = len(pooled_f)
        fl, fh = wilson_interval(sum(pooled_f), n)
        cl, ch = wilson_interval(sum(pooled_c), n)
        d = paired_difference(pooled_c, pooled_f)
        over_seeds = scenario_paired_interval(per_seed)
        rows.append([f"**{name}, pooled**", f"{len(per_seed)} seeds",
                     f"{sum(pooled_f)}/{n} ({100 * fl:.0f}-{100 * fh:.0f} %)",
                     f"{sum(pooled_c)}/{n} ({100 * cl:.0f}-{100 * ch:.0f} %)",
                     f"over pairs {_diff_cell(d)}; **over seeds {_diff_cell(over_seeds)}**", f"{d['b']} / {d['c']}"])
        for t in sorted(by_task, key=int):
            f, c = by_task[t]
            task_rows.append([name, t, f"{sum(f)}/{len(f)}", f"{sum(c)}/{len(c)}",
                              _diff_cell(paired_difference(c, f))])
    return (markdown_table(["set-up", "seed", "float32", "coded", "coded - float32, points (95 %)",
                            "discordant: coded only / float32 only"], rows)
            + "\n\nPer task, all seeds pooled:\n\n"
            + markdown_table(["set-up", "task", "float32", "coded", "coded - float32, over pairs (95 %)"], task_rows))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_parity_arguments(parser, store_help="the float32 store")
    parser.add_argument("--dtype", default="u5-sqrt")
    parser.add_argument("--work", type=Path, default=Path("runs/parity"))
    parser.add_argument("--float-run-dir", default=None,
                        help="the float32 multitask arm's run dir, '{seed}' filled in "
                             "(default: <work>/float32/multitask/seed<seed>)")
    parser.add_argument("--setups", nargs="+", default=["multitask", "single"], choices=["multitask", "single"])
    parser.add_argument("--single-stage", type=int, default=2)
    parser.add_argument("--single-epochs", type=int, default=None)
    parser.add_argument("--episodes", type=int, default=10, help="per task and arm (multitask)")
    parser.add_argument("--single-episodes", type=int, default=20)
    parser.add_argument("--table-from", type=Path, default=None, help="print the tables of a finished --json and exit")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")

    if args.table_from is not None:
        recorded = json.loads(args.table_from.read_text())
        setups = {k: _as_seeds(v, recorded.get("seed")) for k, v in recorded["setups"].items()}
        print(f"coded = {recorded['dtype']}; protocol {recorded['protocol']} on {recorded['suite']}, "
              f"store {recorded['store']}")
        print(summarise_seeds(setups))
        return 0
    if len(args.seeds) > 1 and args.float_run_dir is not None and "{seed}" not in args.float_run_dir:
        parser.error("--float-run-dir must contain '{seed}' when several --seeds train")
    src = MemoryStore.open(args.store, create=False, clean=False)
    if src.dtype != "float32":
        parser.error(f"{args.store} holds {src.dtype}; the reference arm needs a float32 store")
    # the store's frames decide the render profile every arm trains and plays under
    _, profile = split_embedding_source_id(src.image_encoder_id)
    base_cfg = multitask_config(args, args.seeds[0])
    base_cfg.env.render_profile = profile_from_id(profile)
    encoder = get_image_encoder(base_cfg.encoder.image_encoder, checkpoint=base_cfg.encoder.image_checkpoint,
                                num_threads=1)
    if rollout_image_source_id(encoder.encoder_id, base_cfg) != src.image_encoder_id:
        parser.error(f"{args.store} holds {src.image_encoder_id!r}, the protocol encodes with {encoder.encoder_id!r}")
    pool = RolloutPool(args.workers, cache=EpisodeCache(args.episode_cache or args.work / "episodes"))
    stages = src.stages()
    tasks = list(base_cfg.tasks)[:len(stages)]
    if args.episodes > len(base_cfg.env.deploy_init_states) or args.single_episodes > len(base_cfg.env.deploy_init_states):
        parser.error(f"at most {len(base_cfg.env.deploy_init_states)} episodes per task: pairs are keyed by "
                     "deployment init state")
    results: dict[str, Any] = json.loads(args.json.read_text()) if args.json and args.json.is_file() else {}
    current = {"protocol": args.protocol, "suite": args.suite, "store": args.store, "dtype": args.dtype,
               "render_profile": profile}
    if mismatch := _settings_mismatch(results, current):
        parser.error(f"{args.json} holds seeds of another set-up ({'; '.join(mismatch)}); give another --json")
    old_seed = results.pop("seed", None)
    results.update({**current, "image_encoder_id": src.image_encoder_id})
    setups = results.setdefault("setups", {})
    for key in list(setups):
        setups[key] = _as_seeds(setups[key], old_seed)
    try:
        for setup in args.setups:
            for seed in args.seeds:
                cfg = copy.deepcopy(base_cfg)
                cfg.seed = seed
                if setup == "multitask":
                    float_store, ids, arm_tasks, episodes, setup_cfg = src, None, tasks, args.episodes, cfg
                    key, name = "multitask", "multitask"
                else:
                    stage = stages[args.single_stage]
                    ids = src.demo_ids(stage=stage)
                    float_store = coded_copy(src, args.work / "stores" / "float32" / f"stage{stage}", "float32",
                                             ids, None)
                    arm_tasks, episodes = [tasks[args.single_stage]], args.single_episodes
                    setup_cfg = cfg
                    setup_cfg.tasks = arm_tasks
                    # the multitask stage's gradient steps by default: epochs x all stages' demos
                    setup_cfg.train.n_epochs = args.single_epochs or base_cfg.train.n_epochs * len(stages)
                    key = f"single{stage}-epochs{setup_cfg.train.n_epochs}"
                    name = f"single (stage {stage}, {setup_cfg.train.n_epochs} epochs)"
                before = setups.get(name, {})
                for field, value in (("n_epochs", setup_cfg.train.n_epochs), ("episodes_per_task", episodes)):
                    if before.get(field, value) != value:
                        parser.error(f"{args.json}: the {name} seeds so far have {field} {before[field]}, "
                                     f"this run {value}; give another --json")
                coded_store = coded_copy(src, args.work / "stores" / args.dtype / ("all" if ids is None else f"stage{stage}"),
                                         args.dtype, ids, encoder.output_range)
                float_dir = args.work / "float32" / key / f"seed{seed}"
                if setup == "multitask" and args.float_run_dir is not None:
                    float_dir = Path(args.float_run_dir.format(seed=seed))
                coded_dir = args.work / args.dtype / key / f"seed{seed}"
                arms = {}
                for arm, store, run_dir in (("float32", float_store, float_dir), ("coded", coded_store, coded_dir)):
                    checkpoint = train_arm(setup_cfg, store, run_dir)
                    t0 = time.perf_counter()
                    arms[arm] = play(pool, checkpoint, setup_cfg, arm_tasks, episodes, src.image_encoder_id)
                    logger.info("%s seed %d %s: %d/%d successes (%.0f s of episodes)", name, seed, arm,
                                sum(sum(v.values()) for v in arms[arm].values()),
                                sum(len(v) for v in arms[arm].values()), time.perf_counter() - t0)
                record = setups.setdefault(name, {"seeds": {}})
                record["seeds"][str(seed)] = {
                    "float32": {str(t): {str(i): s for i, s in v.items()} for t, v in arms["float32"].items()},
                    "coded": {str(t): {str(i): s for i, s in v.items()} for t, v in arms["coded"].items()},
                    "float_run_dir": str(float_dir), "coded_run_dir": str(coded_dir),
                }
                record.update({"n_epochs": setup_cfg.train.n_epochs, "episodes_per_task": episodes})
                if args.json:
                    args.json.parent.mkdir(parents=True, exist_ok=True)
                    args.json.write_text(json.dumps(results, indent=2) + "\n")
    finally:
        pool.close()
    print(f"coded = {args.dtype}; protocol {args.protocol} on {args.suite}, render profile {profile}, "
          f"seeds {args.seeds}")
    print(summarise_seeds(setups))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
