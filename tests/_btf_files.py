"""BTF files as a test damages them: a slice written as it is, btf.json edited in place."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def write_raw_exr(path: Path, image: np.ndarray) -> None:
    """An RGB half-float OpenEXR file holding ``image`` as it is (NaN, infinity, negatives)."""
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGB": image.astype(np.float16)}).write(str(path))


def edit_btf_json(folder: Path, edit: Callable[[dict[str, Any]], object]) -> Path:
    """Apply ``edit`` to the folder's btf.json in place; the file's path."""
    path = folder / "btf.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))
    return path
