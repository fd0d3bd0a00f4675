"""One Prefect test harness for every flow test (started once, ~8-12 s), and nowhere else.

The fixture is autouse and session-scoped in this directory's conftest, so only tests under
tests/flows/ start it, and they share one temporary API server, one PREFECT_HOME (a temp dir, so
cached task results never leak between sessions) and analytics off.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

# Before anything imports prefect: its settings (PREFECT_HOME, result storage) are read at import.
_PREFECT_HOME = tempfile.mkdtemp(prefix="prefect_home_")
os.environ["PREFECT_HOME"] = _PREFECT_HOME
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
os.environ.pop("PREFECT_API_URL", None)  # a developer's server must not receive test runs


@pytest.fixture(scope="session", autouse=True)
def prefect_harness():
    from prefect.settings import PREFECT_HOME, PREFECT_LOCAL_STORAGE_PATH, temporary_settings
    from prefect.testing.utilities import prefect_test_harness

    updates = {PREFECT_HOME: _PREFECT_HOME, PREFECT_LOCAL_STORAGE_PATH: os.path.join(_PREFECT_HOME, "storage")}
    with temporary_settings(updates=updates), prefect_test_harness(server_startup_timeout=120):
        yield _PREFECT_HOME
    shutil.rmtree(_PREFECT_HOME, ignore_errors=True)
