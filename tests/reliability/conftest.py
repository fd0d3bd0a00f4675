"""Fixtures of the reliability drills; the helpers live in ``drills.py``."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from drills import IngestWorker  # noqa: E402


@pytest.fixture(scope="session")
def ingest_worker():
    worker = IngestWorker()
    yield worker
    worker.close()
