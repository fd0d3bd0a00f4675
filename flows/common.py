"""What every flow shares: config resolution, content-keyed caching, retries, artifacts, progress.

Flows pass only small, JSON-able values between tasks (paths, table names, run ids, config dicts);
the science stays in plain functions of ``pipeline/``, ``store/`` and ``models/``.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import logging
import os
import socket
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

from prefect import get_run_logger
from prefect.artifacts import (
    create_image_artifact,
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)

from pipeline.core.config import RunConfig
from pipeline.core.errors import CheckpointError, LifelongError
from pipeline.core.logs import logs_to
from pipeline.protocols import resolve_config

# ------------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------------


def flow_config(
    suite: str,
    protocol: str,
    overrides: dict[str, Any] | None = None,
    config_file: str | None = None,
    root: str = ".",
) -> RunConfig:
    """The run config a flow works on (the same function the CLI uses)."""
    return resolve_config(protocol, suite, overrides, config_file=config_file, root=root)


def cfg_of(cfg: RunConfig | dict[str, Any]) -> RunConfig:
    """Tasks receive configs as dicts (cheap to pass and to hash); turn one back into a RunConfig."""
    return cfg if isinstance(cfg, RunConfig) else RunConfig.from_dict(cfg)


# ------------------------------------------------------------------------------------------------
# Content-keyed caching: a cache keyed on a path goes stale the moment the file changes
# ------------------------------------------------------------------------------------------------


def file_digest(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """sha256 of a file's bytes, or of a directory's files (relative names + bytes, sorted)."""
    p = Path(path)
    h = hashlib.sha256()
    if p.is_dir():
        for f in sorted(q for q in p.rglob("*") if q.is_file()):
            h.update(str(f.relative_to(p)).encode())
            h.update(b"\0")
            h.update(file_digest(f).encode())
        return h.hexdigest()
    if not p.exists():
        # No digest for a missing file: the task itself must fail with its own clear error.
        return f"missing:{p}"
    with open(p, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def content_cache_key(*file_params: str) -> Callable[[Any, dict[str, Any]], str]:
    """A Prefect ``cache_key_fn`` hashing the *contents* of the files named by ``file_params``
    (parameters holding a path or a list of paths) together with every other parameter (JSON).

    Use it only on tasks whose result is self-contained (numbers, small dicts): a cached result that
    points at files would survive the files' deletion.
    """

    def key(_context: Any, parameters: dict[str, Any]) -> str:
        h = hashlib.sha256()
        rest = {}
        for name, value in sorted(parameters.items()):
            if name in file_params:
                paths = value if isinstance(value, (list, tuple)) else [value]
                for path in paths:
                    h.update(file_digest(path).encode())
            else:
                rest[name] = value
        h.update(json.dumps(rest, sort_keys=True, default=str).encode())
        return h.hexdigest()

    return key


# ------------------------------------------------------------------------------------------------
# Retries: only for failures that can go away (sim / GL start-up), never for bad input
# ------------------------------------------------------------------------------------------------


#: Words in the message of an error raised while a simulator / GL context starts.
_SIM_STARTUP_WORDS = ("egl", "opengl", "glfw", "osmesa", "framebuffer", "mujoco", "render", "context")


def is_transient_sim_error(exc: BaseException) -> bool:
    """Whether an exception looks like a flaky simulator or renderer start-up.

    Yes for OpenGL/EGL/MuJoCo errors and for Runtime/OS errors that mention the renderer; no for
    the project's own ``LifelongError``s (bad suite, missing file, wrong encoder: deterministic) and
    for programming errors (TypeError, KeyError, ...), which a retry would only repeat, slowly.
    """
    if isinstance(exc, LifelongError):
        return False
    module = type(exc).__module__.split(".")[0].lower()
    if module in ("opengl", "mujoco", "robosuite", "glfw"):
        return True
    if isinstance(exc, (RuntimeError, OSError)):
        text = f"{type(exc).__name__} {exc}".lower()
        return any(word in text for word in _SIM_STARTUP_WORDS)
    return False


def retry_on_sim_startup(_task: Any, _task_run: Any, state: Any) -> bool:
    """Prefect retry condition: retry only transient simulator start-up failures."""
    try:
        state.result()
    except Exception as exc:  # noqa: BLE001 - classified below
        return is_transient_sim_error(exc)
    return False


#: Task options for anything that starts a simulator (rendering contexts occasionally fail to start).
SIM_RETRIES: dict[str, Any] = {"retries": 2, "retry_delay_seconds": 5, "retry_condition_fn": retry_on_sim_startup}


# ------------------------------------------------------------------------------------------------
# Artifacts and progress
# ------------------------------------------------------------------------------------------------


def worker_name() -> str:
    """``host:pid`` of the process running a task (shows where a mapped task ran)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """A GitHub-markdown table of ``rows`` (floats with 3 decimals)."""
    if not rows:
        return "_(no rows)_"
    cols = list(columns or rows[0].keys())

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3f}"
        return str(v).replace("|", "\\|")

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def artifact_key(*parts: str) -> str:
    """Prefect artifact keys allow lowercase letters, digits and dashes only."""
    raw = "-".join(parts).lower()
    return "".join(c if c.isalnum() else "-" for c in raw).strip("-")[:100]


def publish_markdown(key: str, markdown: str, description: str | None = None) -> None:
    create_markdown_artifact(markdown=markdown, key=artifact_key(key), description=description)


def publish_table(key: str, rows: Sequence[dict[str, Any]], description: str | None = None) -> None:
    create_table_artifact(table=[dict(r) for r in rows], key=artifact_key(key), description=description)


def publish_image(key: str, png_path: str | os.PathLike, description: str | None = None) -> None:
    """An image artifact of a local PNG (embedded as a data URL: the UI cannot read local files)."""
    data = base64.b64encode(Path(png_path).read_bytes()).decode()
    create_image_artifact(image_url=f"data:image/png;base64,{data}", key=artifact_key(key), description=description)


def publish_files(key: str, title: str, paths: Iterable[str | os.PathLike]) -> None:
    """A markdown artifact listing result files (tables inline for small .md/.csv reports)."""
    parts = [f"# {title}"]
    for path in paths:
        p = Path(path)
        parts.append(f"\n## `{p}`\n")
        if p.suffix == ".md" and p.stat().st_size < 50_000:
            parts.append(p.read_text())
    publish_markdown(key, "\n".join(parts), description=title)


class _RunLoggerHandler(logging.Handler):
    """Re-emits a record of a ``pipeline`` logger on the current Prefect run's logger."""

    def __init__(self, run_logger: Any) -> None:
        super().__init__(logging.INFO)
        self.run_logger = run_logger

    def emit(self, record: logging.LogRecord) -> None:
        self.run_logger.log(record.levelno, record.getMessage())


@contextlib.contextmanager
def forward_logs(logger_name: str = "pipeline") -> Iterator[None]:
    """Within a task or flow run: INFO lines of ``logger_name`` (and its children) also go to the
    run's Prefect log, so the UI shows a long task's phases.  Explicit rather than through
    ``PREFECT_LOGGING_EXTRA_LOGGERS``, which only takes effect if set before Prefect is imported in
    every worker process."""
    with logs_to(_RunLoggerHandler(get_run_logger()), logger_name):
        yield


class Progress:
    """A progress artifact (visible on the flow run's page) advanced as work units finish, and one
    run-log line per unit with the count and the elapsed time (what ``flows.watch`` prints)."""

    def __init__(self, total: int, description: str) -> None:
        self.total = max(int(total), 1)
        self.done = 0
        self.description = description
        self.started = time.monotonic()
        self.id = create_progress_artifact(progress=0.0, description=description)

    def advance(self, n: int = 1) -> None:

        self.done = min(self.total, self.done + n)
        update_progress_artifact(artifact_id=self.id, progress=100.0 * self.done / self.total, description=self.description)
        get_run_logger().info("%s: %d/%d done, %.0f s", self.description, self.done, self.total,
                              time.monotonic() - self.started)


def write_json(path: str | os.PathLike, payload: Any) -> str:
    """Write JSON atomically (temp + rename); returns the path as a string."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True, default=str))
    os.replace(tmp, p)
    return str(p)



# ------------------------------------------------------------------------------------------------
# Where a lifelong run leaves its base policy (read by review and monitor)
# ------------------------------------------------------------------------------------------------


def base_run_dir(cfg: RunConfig, algorithm: str, seed: int) -> str:
    """``<run_dir>/<algorithm>/seed<seed>``: one lifelong run's directory."""
    return str(Path(cfg.run_dir) / algorithm / f"seed{seed}")


BASE_POINTER = "base.json"


def write_base_pointer(run_dir: str, payload: dict[str, Any]) -> str:
    """Record a finished lifelong run (checkpoint path, its digest, store URI, config)."""
    return write_json(Path(run_dir) / BASE_POINTER, payload)


def read_base_pointer(run_dir: str) -> dict[str, Any]:
    path = Path(run_dir) / BASE_POINTER
    if not path.exists():
        raise CheckpointError(
            f"no finished lifelong run in {run_dir!r} (no {BASE_POINTER}); run the lifelong flow first "
            "or pass checkpoint=PATH"
        )
    return json.loads(path.read_text())
