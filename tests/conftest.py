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


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # the slow end-to-end tests first (a stable sort keeps their order and everyone else's):
    # collected last, the longest of them (the bonn81 validation, ~110 s) started last on one
    # core while the other had nothing left to run
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
