"""Fixtures shared by the whole suite.

Real test data (calibration photos and corner files, with their licences) lives in the repository
under tests/data/ (tests/data/calibration/README.md) and ships in the sdist: no test depends on
files beside the checkout.
"""

from __future__ import annotations

import os

import pytest

from tests._threads import one_thread_per_worker


def pytest_configure(config: pytest.Config) -> None:
    # an xdist worker is one core's worth of the run: one BLAS / OpenCV thread (tests/_threads.py)
    if os.environ.get("PYTEST_XDIST_WORKER"):
        one_thread_per_worker()


def _timeout_s(item: pytest.Item) -> float:
    mark = item.get_closest_marker("timeout")
    return float(mark.args[0]) if mark is not None and mark.args else 0.0


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # The slow end-to-end tests first, those given a longer timeout (the longer ones) before
    # the others; a stable sort keeps the order of the rest. xdist (--dist loadgroup, in
    # pyproject.toml) hands the tests out one at a time, in this order, to whichever worker is
    # free: the longest (the bonn81 validation, ~110 s of the 2-core machine) starts at once
    # on one worker while the other runs the rest, instead of last (collected last) or behind
    # every other slow test (when the first worker's batch held them all).
    items.sort(key=lambda item: (item.get_closest_marker("slow") is None, -_timeout_s(item)))
