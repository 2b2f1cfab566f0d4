"""Rig test fixtures.

libgphoto2's virtual camera: python-gphoto2's wheel ships a ``vusb`` port driver that emulates
a USB PTP camera serving the JPEGs of ``VCAMERADIR``. libgphoto2 reads ``IOLIBS`` (where its
port drivers are) and ``VCAMERADIR`` each time it lists ports or opens a camera, so the fixture
:func:`gphoto2_virtual_camera` points them there only for the tests that ask for it and puts
python-gphoto2's own values back afterwards (other tests see no virtual camera).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from rig_helpers import VCAMERA_JPEGS

GPHOTO2_VUSB: Path | None = None

_spec = importlib.util.find_spec("gphoto2")
if _spec is not None and _spec.submodule_search_locations:
    _vusb = Path(list(_spec.submodule_search_locations)[0]) / "libgphoto2" / "vusb"
    if _vusb.is_dir():
        GPHOTO2_VUSB = _vusb


@pytest.fixture
def gphoto2_virtual_camera(monkeypatch, tmp_path_factory):
    """Point libgphoto2 at its virtual USB camera for this test; the folder of JPEGs it serves."""
    if GPHOTO2_VUSB is None:
        pytest.skip("python-gphoto2 with its virtual camera is not installed")
    import gphoto2  # noqa: F401 - on import it sets its default IOLIBS/CAMLIBS, restored after

    folder = tmp_path_factory.mktemp("vcamera")
    for i, blob in enumerate(VCAMERA_JPEGS):
        (folder / f"V{i:03d}.JPG").write_bytes(blob)
    monkeypatch.setenv("IOLIBS", str(GPHOTO2_VUSB))
    monkeypatch.setenv("VCAMERADIR", str(folder))
    return folder
