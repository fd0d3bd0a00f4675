"""Where the ``pipeline`` loggers' INFO lines go while a long call runs.

The plain functions log one line per epoch (``pipeline.lifelong.loop``) and per review phase
(``pipeline.review.run``) and never configure logging themselves.  Callers that show no progress bars
attach a handler for the duration of one call: the CLI with ``--no-progress`` (stderr) and the
flows (the Prefect run log, ``flows.common.forward_logs``).
"""

from __future__ import annotations

import contextlib
import logging
from typing import Iterator


@contextlib.contextmanager
def logs_to(handler: logging.Handler, logger_name: str = "pipeline") -> Iterator[logging.Handler]:
    """Send INFO lines of ``logger_name`` (and its children) to ``handler`` within the block; the
    logger's handlers and level are as before afterwards."""
    source = logging.getLogger(logger_name)
    old_level = source.level
    if source.getEffectiveLevel() > logging.INFO:
        source.setLevel(logging.INFO)
    source.addHandler(handler)
    try:
        yield handler
    finally:
        source.removeHandler(handler)
        source.setLevel(old_level)
