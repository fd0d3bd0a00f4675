"""torch's intra-op thread count and Hugging Face's load-time progress bars, set for one block.

``torch_threads(n)`` runs a block with ``n`` torch threads and restores the previous count
afterwards; the count is process-global, so callers in several Python threads (a thread-pool task
runner) take turns under one lock and no caller changes the count under another.
``quiet_hf_loading()`` hides transformers' per-load progress bars for a block and restores them.
"""

from __future__ import annotations

import contextlib
import threading
from typing import Iterator

import torch

#: torch's thread count is process-global: encoders called from several Python threads (a thread
#: pool task runner) take turns, so one caller cannot change the count under another.
_TORCH_THREADS_LOCK = threading.RLock()


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run a block with ``n`` intra-op threads and restore the previous count afterwards."""
    if n < 1:
        raise ValueError(f"num_threads must be >= 1; got {n}")
    with _TORCH_THREADS_LOCK:
        previous = torch.get_num_threads()
        torch.set_num_threads(n)
        try:
            yield
        finally:
            torch.set_num_threads(previous)


@contextlib.contextmanager
def quiet_hf_loading() -> Iterator[None]:
    """Hide transformers' per-load 'Loading weights' progress bars (they flood worker logs)."""
    # transformers is heavy and only the callers that load a Hugging Face model need it.
    from transformers.utils import logging as hf_logging

    was_enabled = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        if was_enabled:
            hf_logging.enable_progress_bar()
