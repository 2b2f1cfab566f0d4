"""The files the program ships and reads at run time: target layouts and the shutter firmware.

In the repository they sit in the top-level ``resources/`` folder. The wheel installs that folder
as package data at ``processing/resources/`` (a mapping in pyproject.toml), so an installed
btfcap reads them through :mod:`importlib.resources`; a source checkout that runs without being
installed (``PYTHONPATH=.``, an editable install) reads the same files from ``resources/`` itself.

::

    resources/layouts/<name>.json          target layouts (docs/INTERFACES.md schema)
    resources/firmware/btfcap_shutter/     the serial shutter release's Arduino sketch
    resources/firmware/WIRING.md           how to wire it to a camera's remote port
"""

from __future__ import annotations

import json
from importlib import resources as _resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from processing.core.errors import BtfcapError, InputError

DEFAULT_LAYOUT = "pyramid13"
FIRMWARE_SKETCH = "btfcap_shutter"


def resource_root() -> Traversable:
    """The folder of the program's resources (installed package data, or the checkout's).

    Raises
    ------
    BtfcapError
        When neither is there: an install that lost its package data.
    """
    installed = _resources.files("processing") / "resources"
    if installed.is_dir():
        return installed
    checkout = Path(__file__).resolve().parents[2]
    # Only a real source checkout: never a stray "resources" folder beside site-packages.
    if (checkout / "pyproject.toml").is_file() and (checkout / "resources" / "layouts").is_dir():
        return checkout / "resources"
    raise BtfcapError(
        "the program's resources (layouts, firmware) are missing: reinstall btfcap", str(installed)
    )


def layout_names() -> list[str]:
    """The names of the shipped target layouts, sorted (``["pyramid13"]``)."""
    folder = resource_root() / "layouts"
    return sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json"))


def layout_resource(name: str = DEFAULT_LAYOUT) -> Traversable:
    """The shipped layout file ``layouts/<name>.json``.

    Raises
    ------
    InputError
        Naming the file, and the layouts there are, when no such layout is shipped.
    """
    if not name or "/" in name or "\\" in name or name.startswith("."):
        raise InputError(f"not a layout name: {name!r}")
    path = resource_root() / "layouts" / f"{name}.json"
    if not path.is_file():
        known = ", ".join(layout_names()) or "none"
        raise InputError(f"no such target layout (shipped layouts: {known})", str(path))
    return path


def read_layout(name: str = DEFAULT_LAYOUT) -> dict[str, Any]:
    """The shipped layout ``name`` as a dict (not validated: each reader checks its fields).

    Raises
    ------
    InputError
        An unknown name, or a file that is not a JSON object.
    """
    path = layout_resource(name)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InputError(f"not a JSON layout ({exc})", str(path)) from None
    if not isinstance(data, dict):
        raise InputError("not a JSON layout (expected an object)", str(path))
    return data


def firmware_files() -> dict[str, bytes]:
    """Every file of the shutter firmware, by its path relative to ``firmware/`` (POSIX)."""
    root = resource_root() / "firmware"
    out: dict[str, bytes] = {}

    def walk(folder: Traversable, prefix: str) -> None:
        for entry in sorted(folder.iterdir(), key=lambda e: e.name):
            rel = f"{prefix}{entry.name}"
            if entry.is_dir():
                walk(entry, rel + "/")
            elif entry.is_file():
                out[rel] = entry.read_bytes()

    walk(root, "")
    if f"{FIRMWARE_SKETCH}/{FIRMWARE_SKETCH}.ino" not in out:
        raise BtfcapError("the firmware sketch is missing: reinstall btfcap", str(root))
    return out
