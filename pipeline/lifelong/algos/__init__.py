"""Lifelong algorithms, registered by name in ``ALGORITHMS``.

Every module of this package is imported here automatically, so adding a baseline is adding one
module with ``@ALGORITHMS.register("name")``; no other file changes.
"""

from __future__ import annotations

import importlib
import pkgutil

from pipeline.lifelong.algos.base import ALGORITHMS, Algorithm, make_algorithm

for _module in pkgutil.iter_modules(__path__):
    if _module.name != "base":
        importlib.import_module(f"{__name__}.{_module.name}")

__all__ = ["ALGORITHMS", "Algorithm", "make_algorithm"]
