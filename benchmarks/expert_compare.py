"""Expert success before / after a change, paired on the same (suite, task, init state) episodes.

    .venv/bin/python benchmarks/expert_compare.py --before runs/paper50/records_813735e.jsonl \\
        --after runs/paper50/records_final.jsonl --out results/experts/paper50_compare.md

Reads two record files of ``benchmarks/expert_success.py`` (``--records``).  Per task, on the init
states both files hold: the success counts with their 95 % Wilson intervals, the paired
difference after - before with its interval (``report.stats.paired_difference``: only the
discordant episodes carry information), and the init states the change fixed and broke.  A last
row pools every paired episode, and the episodes only one file holds are counted.  Compares one
DART noise level (``--dart-noise``; a clean and a noisy expert are not the same measurement),
and refuses duplicated episodes and files with nothing in common.  The seed is not in the
records: both runs must use the benchmark's default seeds (or the same ``--seed``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # expert_success, its sibling

from expert_success import EpisodeRecord, read_records  # noqa: E402

from pipeline.report.stats import paired_difference, wilson_interval  # noqa: E402
from pipeline.sim.suites import known_suites  # noqa: E402


def _by_episode(records: list[EpisodeRecord]) -> dict[tuple[str, int, int], EpisodeRecord]:
    return {(r.suite, r.task, r.init_state): r for r in records}


def _count(successes: int, n: int) -> str:
    lo, hi = wilson_interval(successes, n)
    return f"{successes}/{n} [{100 * lo:.0f}, {100 * hi:.0f}]"


def compare(before: list[EpisodeRecord], after: list[EpisodeRecord], dart_noise_std: float | None = None) -> list[dict]:
    """One row per task both hold, plus a pooled row: counts, paired difference, changed inits.

    Only records at ``dart_noise_std`` count (None: the files must each hold one level, the same);
    an episode recorded twice in one file is refused, and so is a comparison with no episode in
    common."""
    if dart_noise_std is not None:
        before = [r for r in before if r.dart_noise_std == dart_noise_std]
        after = [r for r in after if r.dart_noise_std == dart_noise_std]
    noise = {r.dart_noise_std for r in before} | {r.dart_noise_std for r in after}
    if len(noise) > 1:
        raise SystemExit(f"the records mix DART noise levels {sorted(noise)}; pick one with --dart-noise")
    b, a = _by_episode(before), _by_episode(after)
    for name, records, by in (("before", before, b), ("after", after, a)):
        if len(by) != len(records):
            raise SystemExit(f"the {name} records hold some episode twice; resumed runs append, they do not repeat")
    common = sorted(set(b) & set(a), key=lambda k: (known_suites().index(k[0]), k[1], k[2]))
    if not common:
        raise SystemExit("the two record files have no (suite, task, init state) episode in common")
    rows, all_before, all_after, all_lengths = [], [], [], 0
    for suite, task in dict.fromkeys((s, t) for s, t, _ in common):
        keys = [k for k in common if k[:2] == (suite, task)]
        ok_b = [b[k].success for k in keys]
        ok_a = [a[k].success for k in keys]
        all_before += ok_b
        all_after += ok_a
        # same success, other length: the change acted on the episode without deciding it
        lengths = sum(1 for k in keys if a[k].success == b[k].success and a[k].length != b[k].length)
        all_lengths += lengths
        rows.append(dict(suite=suite, task=task, n=len(keys), before=sum(ok_b), after=sum(ok_a),
                         diff=paired_difference(ok_a, ok_b), lengths_changed=lengths,
                         fixed=[k[2] for k in keys if a[k].success and not b[k].success],
                         broke=[k[2] for k in keys if b[k].success and not a[k].success]))
    rows.append(dict(suite="all", task=None, n=len(all_before), before=sum(all_before), after=sum(all_after),
                     diff=paired_difference(all_after, all_before), lengths_changed=all_lengths, fixed=[], broke=[],
                     unpaired=(len(b) - len(common), len(a) - len(common))))
    return rows


def markdown(rows: list[dict]) -> str:
    out = ["| suite | task | paired episodes | before | after | after - before [95 %] | fixed inits | broken inits |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        d = r["diff"]
        task = "" if r["task"] is None else str(r["task"])
        # with no success that changed the Wald interval collapses to a point: say so instead, and
        # whether the episodes are identical or only their outcomes are
        if d["b"] + d["c"] > 0:
            interval = f"[{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]"
        elif r["lengths_changed"]:
            interval = f"no success changed; {r['lengths_changed']} lengths did"
        else:
            interval = "no episode changed"
        out.append(f"| {r['suite']} | {task} | {r['n']} | {_count(r['before'], r['n'])} | {_count(r['after'], r['n'])} | "
                   f"{100 * d['diff']:+.1f} {interval} | {r['fixed'] or ''} | {r['broke'] or ''} |")
    left_b, left_a = rows[-1]["unpaired"]
    out.append(f"\nUnpaired episodes left out: {left_b} before, {left_a} after.")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", type=Path, required=True, help="records of the code before the change")
    ap.add_argument("--after", type=Path, required=True, help="records of the code after it")
    ap.add_argument("--dart-noise", type=float, default=None,
                    help="compare only the records at this DART noise std (default: each file holds one level)")
    ap.add_argument("--out", type=Path, help="also write the markdown table here")
    args = ap.parse_args(argv)
    for path in (args.before, args.after):
        if not path.is_file():
            raise SystemExit(f"no records file at {path}")
    table = markdown(compare(read_records(args.before), read_records(args.after), args.dart_noise))
    print(table, end="")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
