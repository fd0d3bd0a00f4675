"""Rasterizer threads of the CPU renderer (Mesa llvmpipe's ``LP_NUM_THREADS``), one value per process.

Without a GPU, MuJoCo's offscreen cameras are drawn by Mesa's llvmpipe, which by default hands
every draw to one rasterizer thread per CPU.  ``EnvConfig.render_threads`` sets that count per
process (0: draw on the calling thread), so that a benchmark can measure what the hand-off costs
next to the default (``benchmarks/rollout_throughput.py --render-threads default 0``; docs/experts.md,
"Render threads").  The count does not change a pixel (tested on whole episodes of both render
profiles), so it is a speed setting, not part of the render profile.

Mesa reads ``LP_NUM_THREADS`` when a process first opens its GL display, so the value must be in
the environment before the process's first camera env, and a process cannot switch afterwards:
``apply_render_threads`` sets it before the first one and refuses a different value later.
"""

from __future__ import annotations

import os

from pipeline.core.config import check_render_threads
from pipeline.core.errors import ValidationError

#: Mesa llvmpipe's environment variable for its rasterizer thread count.
LP_NUM_THREADS = "LP_NUM_THREADS"

#: ``LP_NUM_THREADS`` as it was when this process opened its first camera env (None: unset then);
#: ``_NOT_YET`` until then.
_NOT_YET = object()
_in_effect: object = _NOT_YET


def apply_render_threads(threads: int | None) -> None:
    """Call before opening a camera env: put ``threads`` into ``LP_NUM_THREADS`` if this process has
    not rendered yet, else check that the count in effect is the one asked for.

    ``None`` keeps whatever the environment holds (unset: Mesa's default of one thread per CPU).
    """
    global _in_effect
    check_render_threads(threads)
    if _in_effect is _NOT_YET:
        if threads is not None:
            os.environ[LP_NUM_THREADS] = str(threads)
        _in_effect = os.environ.get(LP_NUM_THREADS)
        return
    if threads is not None and _in_effect != str(threads):
        shown = "unset (Mesa's default)" if _in_effect is None else _in_effect
        raise ValidationError(
            f"env.render_threads={threads}, but this process opened its first camera env with "
            f"{LP_NUM_THREADS} {shown}; Mesa reads it once per process, so run this setting in a new process"
        )


def render_threads_in_effect() -> str | None:
    """``LP_NUM_THREADS`` as this process's renderer reads it (the environment's value before the
    first camera env)."""
    return os.environ.get(LP_NUM_THREADS) if _in_effect is _NOT_YET else _in_effect  # type: ignore[return-value]
