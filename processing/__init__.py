"""btfcap's numerics and session store, as a library: no Qt, no hardware, no faces.

The code lives in one wing a stage of the data (``core``, ``texture``, ``store``, ``formats``,
``btf``, ``acquire``, ``jobs``, ``outputs``, ``synth``); the names a Python user needs are
importable from here. They load on first use, so ``import processing`` stays cheap::

    from processing import Session, calibrate, process, analyze, transfer
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from processing.core.version import __version__

# name -> the wing module that defines it ("module:attribute" where the name differs)
_SURFACE = {
    "SteerablePyramid": "texture.pyramid",
    "SliceStats": "texture.statistics",
    "analyze": "texture.statistics",
    "blend": "texture.statistics",
    "transfer": "texture.statistics",
    "Session": "store.session",
    "Shot": "store.session",
    "read_photo": "formats.photos",
    "open_btf": "formats.btf_io",
    "writer_for": "formats.btf_io",
    "MeasuredSet": "btf.measured",
    "MeasuredSlice": "btf.measured",
    "Reconstructor": "btf.reconstruct",
    "SliceEngine": "btf.engine",
    "reconstruct": "jobs.reconstruction",
    "reconstruct_measured": "jobs.reconstruction",
    "read_stats_btf": "btf.stats_btf",
    "write_stats_btf": "btf.stats_btf",
    "light_direction_from_sphere": "acquire.lights",
    "calibrate": "acquire.pipeline",
    "process": "acquire.pipeline",
    "load_measured": "acquire.pipeline",
    "run_btf_job": "jobs.btf_job",
    "make_executor": "jobs.executors",
    "export_format": "outputs.export",
    "export_bundle": "outputs.export",
    "export": "outputs.export:export_format",
    "BONN81": "core.directions",
    "PAPER13": "core.directions",
    "direction_set": "core.directions",
    "BtfcapError": "core.errors",
    "InputError": "core.errors",
    "SessionError": "core.errors",
    "Cancelled": "core.errors",
    "CancelToken": "core.progress",
    "Progress": "core.progress",
}

__all__ = [
    "__version__",
    "SteerablePyramid",
    "SliceStats",
    "analyze",
    "blend",
    "transfer",
    "Session",
    "Shot",
    "read_photo",
    "open_btf",
    "writer_for",
    "MeasuredSet",
    "MeasuredSlice",
    "Reconstructor",
    "SliceEngine",
    "reconstruct",
    "reconstruct_measured",
    "read_stats_btf",
    "write_stats_btf",
    "light_direction_from_sphere",
    "calibrate",
    "process",
    "load_measured",
    "run_btf_job",
    "make_executor",
    "export_format",
    "export_bundle",
    "export",
    "BONN81",
    "PAPER13",
    "direction_set",
    "BtfcapError",
    "InputError",
    "SessionError",
    "Cancelled",
    "CancelToken",
    "Progress",
]


def __getattr__(name: str) -> Any:
    wing = _SURFACE.get(name)
    if wing is None:
        raise AttributeError(f"module 'processing' has no attribute {name!r}")
    module, _, attribute = wing.partition(":")
    value = getattr(importlib.import_module(f"processing.{module}"), attribute or name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


if TYPE_CHECKING:
    from processing.acquire.lights import light_direction_from_sphere
    from processing.acquire.pipeline import calibrate, load_measured, process
    from processing.btf.engine import SliceEngine
    from processing.btf.measured import MeasuredSet, MeasuredSlice
    from processing.btf.reconstruct import Reconstructor
    from processing.btf.stats_btf import read_stats_btf, write_stats_btf
    from processing.core.directions import BONN81, PAPER13, direction_set
    from processing.core.errors import BtfcapError, Cancelled, InputError, SessionError
    from processing.core.progress import CancelToken, Progress
    from processing.formats.btf_io import open_btf, writer_for
    from processing.formats.photos import read_photo
    from processing.jobs.btf_job import run_btf_job
    from processing.jobs.executors import make_executor
    from processing.jobs.reconstruction import reconstruct, reconstruct_measured
    from processing.outputs.export import export_bundle, export_format
    from processing.outputs.export import export_format as export
    from processing.store.session import Session, Shot
    from processing.texture.pyramid import SteerablePyramid
    from processing.texture.statistics import SliceStats, analyze, blend, transfer
