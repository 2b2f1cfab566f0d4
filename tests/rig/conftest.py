"""Rig test fixtures. libgphoto2's virtual camera is set up here, before the library loads:
``IOLIBS`` points at the ``vusb`` port driver python-gphoto2's wheel ships and ``VCAMERADIR``
at a folder of JPEGs the virtual camera serves."""

from __future__ import annotations

import atexit
import importlib.util
import os
import shutil
import tempfile
from pathlib import Path

from ._helpers import tiny_jpeg

VCAMERA_JPEGS: list[bytes] = [tiny_jpeg(1000 + i, (64, 48)) for i in range(3)]
GPHOTO2_VUSB: Path | None = None

_spec = importlib.util.find_spec("gphoto2")
if _spec is not None and _spec.submodule_search_locations:
    _vusb = Path(list(_spec.submodule_search_locations)[0]) / "libgphoto2" / "vusb"
    if _vusb.is_dir():
        GPHOTO2_VUSB = _vusb
        _vdir = Path(tempfile.mkdtemp(prefix="btfcap-vcamera-"))
        atexit.register(shutil.rmtree, _vdir, True)
        for i, blob in enumerate(VCAMERA_JPEGS):
            (_vdir / f"V{i:03d}.JPG").write_bytes(blob)
        os.environ["IOLIBS"] = str(_vusb)
        os.environ["VCAMERADIR"] = str(_vdir)
