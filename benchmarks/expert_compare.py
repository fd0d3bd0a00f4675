"""Expert success before / after a change, paired on the same (suite, task, init state) episodes.

    .venv/bin/python benchmarks/expert_compare.py --before runs/paper50/records_813735e.jsonl \\
        --after runs/paper50/records_final.jsonl --out results/experts/paper50_compare.md

Reads two record files of ``benchmarks/expert_success.py`` (``--records``).  Per task, on the init
states both files hold: the success counts with their 95 % Wilson intervals, the paired
difference after - before with its interval (``report.stats.paired_difference``: only the
discordant episodes carry information), and the init states the change fixed and broke.  A last
row pools every paired episode.  Refuses files whose records differ in DART noise (a clean and a
noisy expert are not the same measurement).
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


def compare(before: list[EpisodeRecord], after: list[EpisodeRecord]) -> list[dict]:
    """One row per task both hold, plus a pooled row: counts, paired difference, changed inits."""
    noise = {r.dart_noise_std for r in before} | {r.dart_noise_std for r in after}
    if len(noise) > 1:
        raise SystemExit(f"the records mix DART noise levels {sorted(noise)}; compare like with like")
    b, a = _by_episode(before), _by_episode(after)
    common = sorted(set(b) & set(a), key=lambda k: (known_suites().index(k[0]), k[1], k[2]))
    rows, all_before, all_after = [], [], []
    for suite, task in dict.fromkeys((s, t) for s, t, _ in common):
        keys = [k for k in common if k[:2] == (suite, task)]
        ok_b = [b[k].success for k in keys]
        ok_a = [a[k].success for k in keys]
        all_before += ok_b
        all_after += ok_a
        rows.append(dict(suite=suite, task=task, n=len(keys), before=sum(ok_b), after=sum(ok_a),
                         diff=paired_difference(ok_a, ok_b),
                         fixed=[k[2] for k in keys if a[k].success and not b[k].success],
                         broke=[k[2] for k in keys if b[k].success and not a[k].success]))
    rows.append(dict(suite="all", task=None, n=len(all_before), before=sum(all_before), after=sum(all_after),
                     diff=paired_difference(all_after, all_before), fixed=[], broke=[]))
    return rows


def markdown(rows: list[dict]) -> str:
    out = ["| suite | task | paired episodes | before | after | after - before [95 %] | fixed inits | broken inits |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        d = r["diff"]
        task = "" if r["task"] is None else str(r["task"])
        out.append(f"| {r['suite']} | {task} | {r['n']} | {_count(r['before'], r['n'])} | {_count(r['after'], r['n'])} | "
                   f"{100 * d['diff']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}] | "
                   f"{r['fixed'] or ''} | {r['broke'] or ''} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", type=Path, required=True, help="records of the code before the change")
    ap.add_argument("--after", type=Path, required=True, help="records of the code after it")
    ap.add_argument("--out", type=Path, help="also write the markdown table here")
    args = ap.parse_args(argv)
    for path in (args.before, args.after):
        if not path.is_file():
            raise SystemExit(f"no records file at {path}")
    table = markdown(compare(read_records(args.before), read_records(args.after)))
    print(table, end="")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
