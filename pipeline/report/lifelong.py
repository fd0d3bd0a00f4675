"""The lifelong phase's report: the success matrix, LIBERO's transfer metrics, reference rows.

- ``lifelong_metrics``: FWT, NBT and AUC of a success matrix (``c[i, j]`` = success on stage j's
  task after training stage i).
- ``load_success_matrix`` / ``final_task_success``: a run's ``success_matrix.json``; a reference
  row from another run's last row (e.g. multitask's one joint row).
- ``expert_task_success``: a reference row of the scripted experts from
  ``benchmarks/expert_success.py --records``, for one DART noise setting the caller names.
- ``lifelong_table`` / ``write_lifelong_report``: ``<run_dir>/report/lifelong.md`` (+ CSV), cells
  in % with Wilson intervals.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from pipeline.core.errors import ValidationError
from pipeline.lifelong.loop import success_matrix_array
from pipeline.report.stats import wilson_interval
from pipeline.report.tables import Table, write_table


def lifelong_metrics(matrix: np.ndarray) -> dict[str, float]:
    """LIBERO's FWT, NBT and AUC of a success matrix ``c[i, j]`` = success on stage j's task after
    training stage i (rows past a task's own stage only; NaN = not evaluated), rates in [0, 1].

    With K stages and ``c[k, k]`` the success of the checkpoint kept for stage k (this project keeps
    the best evaluated one, so LIBERO's average over epochs is not available here):

    - FWT = mean_k c[k, k]: how well each task is learnt when it arrives;
    - NBT = mean over k < K-1 of mean_{t > k} (c[k, k] - c[t, k]): forgetting, positive = forgot;
    - AUC = mean_k (c[k, k] + sum_{t > k} c[t, k]) / (K - k): success over a task's whole life.

    A single-stage matrix (multitask) has FWT = AUC = its mean and no NBT (NaN).
    """
    c = np.asarray(matrix, dtype=np.float64)
    if c.ndim == 2 and c.shape[0] == 1 and c.shape[1] > 0:  # one joint stage over every task
        mean = float(np.nanmean(c[0]))
        return {"fwt": mean, "nbt": float("nan"), "auc": mean}
    if c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] == 0:
        raise ValidationError(f"a success matrix must be K x K (or 1 x K); got shape {c.shape}")
    k_stages = c.shape[0]
    diag = np.diag(c)
    if np.isnan(diag).any():
        raise ValidationError("the success matrix lacks a task's own-stage success (NaN on the diagonal)")
    nbt = [float(np.mean(diag[k] - c[k + 1:, k])) for k in range(k_stages - 1)]
    auc = [float((diag[k] + c[k + 1:, k].sum()) / (k_stages - k)) for k in range(k_stages)]
    return {"fwt": float(diag.mean()), "nbt": float(np.mean(nbt)) if nbt else float("nan"), "auc": float(np.mean(auc))}


def load_success_matrix(path: str | os.PathLike) -> tuple[list[int], np.ndarray]:
    """(stage tasks, matrix) of a lifelong run's ``success_matrix.json`` (None -> NaN)."""
    data = json.loads(Path(path).read_text())
    matrix = success_matrix_array(data.get("rows") or [])
    if matrix is None:
        raise ValidationError(f"{path} holds no success rows: train with --evaluate (and eval_every > 0)")
    return list(data["stage_tasks"]), matrix


def final_task_success(path: str | os.PathLike) -> dict[int, float]:
    """Each task's success in the last row of a run's success matrix (a reference: multitask's one row)."""
    tasks, matrix = load_success_matrix(path)
    return {t: float(v) for t, v in zip(tasks, matrix[-1]) if not np.isnan(v)}


def expert_task_success(records_path: str | os.PathLike, suite: str, init_states: Sequence[int] | None = None,
                        *, dart_noise_std: float) -> dict[int, float]:  # fmt: skip
    """Per-task success of the scripted experts from ``benchmarks/expert_success.py --records``
    (JSON lines), optionally only over ``init_states`` (e.g. the deployment ones).

    Only episodes run with ``dart_noise_std`` count (the caller says which: 0 is the expert as it
    is, the reference a policy is compared with; records written before the field existed are
    clean).  One records file may hold both settings, and averaging them would describe neither."""
    records = Path(records_path)
    wanted = set(init_states) if init_states is not None else None
    if not records.is_file():
        # the command that makes exactly the records asked for (expert_success.py takes a comma list)
        inits = ",".join(str(i) for i in sorted(wanted)) if wanted else "0-49"
        raise ValidationError(f"expert records {records} not found; make them with "
                              f"benchmarks/expert_success.py --suite {suite} --inits {inits} "
                              f"--dart-noise {dart_noise_std:g} --records {records}")  # fmt: skip
    per: dict[int, list[bool]] = {}
    for line in records.read_text().splitlines():
        if not line.strip():
            continue
        r = json.loads(line)
        noise = float(r.get("dart_noise_std", 0.0))
        if r["suite"] == suite and (wanted is None or r["init_state"] in wanted) and noise == dart_noise_std:
            per.setdefault(int(r["task"]), []).append(bool(r["success"]))
    if not per:
        raise ValidationError(f"{records_path} has no {suite} episodes with DART noise {dart_noise_std} "
                              "on the requested init states")  # fmt: skip
    return {t: float(np.mean(v)) for t, v in sorted(per.items())}


def _pct(v: float, n_episodes: int | None) -> str:
    if v is None or math.isnan(v):
        return "-"
    if not n_episodes:
        return f"{100 * v:.0f}"
    lo, hi = wilson_interval(int(round(v * n_episodes)), n_episodes)
    return f"{100 * v:.0f} ({100 * lo:.0f}-{100 * hi:.0f})"


def lifelong_table(stage_tasks: Sequence[int], matrix: np.ndarray, references: dict[str, dict[int, float]],
                   n_episodes: int | None = None) -> Table:  # fmt: skip
    """Rows "after stage i" of the success matrix, then one row per reference (multitask, expert),
    columns the tasks in stage order plus the row's mean; cells in % with the 95% Wilson interval
    when ``n_episodes`` (per task and evaluation) is given."""
    tasks = list(stage_tasks)
    header = ["after"] + [f"task {t}" for t in tasks] + ["mean of evaluated"]
    cells, records = [], []
    for i, row in enumerate(np.asarray(matrix, dtype=float)):
        label = f"stage {i}" if len(matrix) > 1 else "joint training"
        cells.append([label] + [_pct(v, n_episodes) for v in row] + [f"{100 * np.nanmean(row):.1f}"])
        records.append({"row": label, **{f"task_{t}": (None if np.isnan(v) else float(v)) for t, v in zip(tasks, row)}})
    for name, success in references.items():
        values = [success.get(t, float("nan")) for t in tasks]
        mean = np.nanmean(values) if not all(math.isnan(v) for v in values) else float("nan")
        cells.append([name] + [_pct(v, None) for v in values] + [f"{100 * mean:.1f}"])
        records.append({"row": name, **{f"task_{t}": (None if math.isnan(v) else float(v)) for t, v in zip(tasks, values)}})
    return header, cells, records


def write_lifelong_report(run_dir: str | os.PathLike, references: dict[str, dict[int, float]] | None = None,
                          n_episodes: int | None = None) -> Path:  # fmt: skip
    """``<run_dir>/report/lifelong.md`` (+ CSV): the run's success matrix, LIBERO's FWT / NBT / AUC
    and the reference rows; returns the markdown path."""
    run_dir = Path(run_dir)
    path = run_dir / "success_matrix.json"
    if not path.is_file():
        raise ValidationError(f"no success matrix at {str(path)!r}; run `lifelong train --evaluate` first")
    tasks, matrix = load_success_matrix(path)
    out = run_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    md = write_table(out, "lifelong", "Success matrix (%, rows: after training stage i)",
                     lifelong_table(tasks, matrix, references or {}, n_episodes))  # fmt: skip
    m = lifelong_metrics(matrix)
    fmt = {k: ("-" if math.isnan(v) else f"{100 * v:.1f}") for k, v in m.items()}
    text = (md + f"\nFWT {fmt['fwt']}, NBT {fmt['nbt']} (forgetting; lower is better), AUC {fmt['auc']} "
            "(LIBERO's metrics over the kept checkpoints, in %).\n")  # fmt: skip
    (out / "lifelong.md").write_text(text)
    return out / "lifelong.md"
