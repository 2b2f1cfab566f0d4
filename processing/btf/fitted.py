"""What a reconstruction fits to its measured set, saved once and loaded by every engine.

Before its first slice a :class:`processing.btf.reconstruct.Reconstructor` fits models to the
whole measured set: the per-view tone models (:class:`processing.btf.tone.ToneModel`, 8–14 s at
512²), the top view's per-pixel model, the relief by photometric stereo and its calibration, and
per view the remap tables of parallax (40–250 ms a view). They depend on the measured set alone,
so a job fits them once, in its own process, and each worker loads them
(:meth:`~processing.btf.reconstruct.Reconstructor.adopt_fits`) instead of fitting them again.

The file holds no pickle: a JSON header, then the state's arrays, raw, each at an offset that is
a multiple of 64 bytes. The state is encoded generically, by walking each model's attributes
(arrays, numbers, strings, lists, tuples, dicts, and objects of ``processing`` classes,
themselves walked), so a model that comes to hold other arrays needs no change here; anything
else is refused when saving, naming the attribute. An array is stored as the memory it lies in
(its base array's bytes, dtype and shape) with its own offset and strides there, and numbers
through JSON (which round-trips a float exactly): the loaded models are laid out in memory as
the fitted ones, so the arithmetic on them, whose rounding can depend on the layout (a BLAS
product over a strided view), is the same, and so are the slices.

Loaded from a file on this machine the arrays are memory-mapped read-only (the remap tables:
127 MB for 81 views at 512²): the worker processes of a machine share one copy, the page
cache's.
"""

from __future__ import annotations

import importlib
import json
import mmap
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from processing.core.errors import InputError
from processing.store.durable import DurableFile, write_error

FORMAT = "btfcap-reconstruction-fits"
FORMAT_VERSION = 1
MAGIC = b"BTFCAPFT"
ALIGN = 64
"""Every stored buffer starts at a multiple of this many bytes (SIMD loads, cache lines)."""

_PACKAGE = "processing."
"""Objects are encoded (and decoded) only of classes of this package."""


class _Buffers:
    """The arrays' base buffers as they are saved: each once, whatever number of views of it
    the state holds."""

    def __init__(self) -> None:
        self.roots: list[np.ndarray] = []
        self._index: dict[int, int] = {}

    def add(self, arr: np.ndarray) -> dict[str, Any]:
        root = arr
        while isinstance(root.base, np.ndarray):
            root = root.base
        if not (root.flags.c_contiguous or root.flags.f_contiguous) or root.dtype != arr.dtype:
            root = arr = arr.copy()  # a view of a strided base or of other dtype: its own copy
        k = self._index.get(id(root))
        if k is None:
            k = self._index[id(root)] = len(self.roots)
            self.roots.append(root)
        offset = arr.__array_interface__["data"][0] - root.__array_interface__["data"][0]
        return {"b": k, "off": int(offset), "shape": list(arr.shape), "strides": list(arr.strides)}


def encode_state(value: Any, arrays: _Buffers, where: str = "state") -> Any:
    """The JSON node of ``value``, its arrays' buffers put in ``arrays``.

    Raises
    ------
    TypeError
        Naming the attribute (``where``) that holds something that cannot be encoded without
        pickle (an object array, a function, a class from outside the package).
    """
    if isinstance(value, (np.ndarray, np.generic)):
        arr = np.asarray(value)
        if arr.dtype.hasobject:
            raise TypeError(f"{where}: an array of Python objects cannot be saved")
        return {"a": arrays.add(arr), "scalar": isinstance(value, np.generic)}
    if value is None or isinstance(value, (bool, int, float, str)):
        return {"v": value}
    if isinstance(value, (list, tuple)):
        items = [encode_state(v, arrays, f"{where}[{k}]") for k, v in enumerate(value)]
        return {"t" if isinstance(value, tuple) else "l": items}
    if isinstance(value, dict):
        pairs = [
            [encode_state(k, arrays, f"{where} key"), encode_state(v, arrays, f"{where}[{k!r}]")]
            for k, v in value.items()
        ]
        return {"m": pairs}
    cls = type(value)
    if cls.__module__.startswith(_PACKAGE) and hasattr(value, "__dict__"):
        fields = {k: encode_state(v, arrays, f"{where}.{k}") for k, v in vars(value).items()}
        return {"o": f"{cls.__module__}:{cls.__qualname__}", "f": fields}
    raise TypeError(f"{where}: a {cls.__module__}.{cls.__qualname__} cannot be saved")


def decode_state(node: Any, roots: Sequence[np.ndarray]) -> Any:
    """The value :func:`encode_state` encoded as ``node``, its arrays views of ``roots`` (the
    saved base arrays, in order, each flat: the views' offsets and strides say the rest)."""
    if "a" in node:
        a = node["a"]
        root = roots[int(a["b"])]
        arr = np.ndarray(
            tuple(a["shape"]), root.dtype, buffer=root, offset=int(a["off"]),
            strides=tuple(a["strides"]),
        )  # fmt: skip
        return arr[()] if node.get("scalar") else arr
    if "v" in node:
        return node["v"]
    if "l" in node:
        return [decode_state(v, roots) for v in node["l"]]
    if "t" in node:
        return tuple(decode_state(v, roots) for v in node["t"])
    if "m" in node:
        return {decode_state(k, roots): decode_state(v, roots) for k, v in node["m"]}
    if "o" in node:
        module, _, name = str(node["o"]).partition(":")
        if not module.startswith(_PACKAGE):
            raise ValueError(f"an object of {node['o']!r} is not this program's")
        cls: Any = importlib.import_module(module)
        for part in name.split("."):
            cls = getattr(cls, part)
        obj = cls.__new__(cls)
        # the fields as fitted, without __init__ (which would fit again)
        obj.__dict__.update({k: decode_state(v, roots) for k, v in node["f"].items()})
        return obj
    raise ValueError(f"not a state node: {sorted(node)}")


def _padded(n: int) -> int:
    return -(-n // ALIGN) * ALIGN


def save_fits(state: dict[str, Any], path: str | Path, measured_sha256: str) -> Path:
    """Write a reconstruction's fitted ``state`` to ``path`` (durably), tied to the measured
    set's file by its sha256.

    Raises
    ------
    TypeError
        When the state holds something that cannot be saved (see :func:`encode_state`).
    BtfcapError
        Naming the file when it cannot be written.
    """
    path = Path(path)
    buffers = _Buffers()
    root = encode_state(state, buffers)
    described, offset = [], 0
    for arr in buffers.roots:
        described.append(
            {
                "dtype": arr.dtype.str,
                "shape": list(arr.shape),
                "offset": offset,
            }
        )
        offset += _padded(arr.nbytes)
    header = json.dumps(
        {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "measured_sha256": measured_sha256,
            "buffers": described,
            "state": root,
        }
    ).encode()
    start = _padded(len(MAGIC) + 8 + len(header))  # where the first buffer begins
    try:
        with DurableFile(path) as f:
            out = f.file
            out.write(MAGIC + struct.pack("<Q", len(header)) + header)
            out.write(b"\0" * (start - len(MAGIC) - 8 - len(header)))
            for arr in buffers.roots:
                out.write(arr.reshape(-1, order="A").view(np.uint8).tobytes())
                out.write(b"\0" * (_padded(arr.nbytes) - arr.nbytes))
    except OSError as exc:
        raise write_error(exc, path) from exc
    return path


def load_fits(path: str | Path, measured_sha256: str, *, mmap_arrays: bool = True) -> Any:
    """The state :func:`save_fits` wrote, for the measured set whose file has ``measured_sha256``.

    Parameters
    ----------
    mmap_arrays : bool
        Memory-map the file (its arrays read-only; they stay valid after the file is removed).
        Off, the file is read into memory.

    Raises
    ------
    InputError
        Naming the file: missing, not such a file, damaged, or fitted to another measured set.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            lead = f.read(len(MAGIC) + 8)
            if len(lead) < len(MAGIC) + 8 or lead[: len(MAGIC)] != MAGIC:
                raise InputError("not a reconstruction-fits file", path)
            header = json.loads(f.read(struct.unpack("<Q", lead[len(MAGIC) :])[0]))
            if header.get("format") != FORMAT:
                raise InputError(f"not a reconstruction-fits file ({header.get('format')!r})", path)
            if int(header.get("version", 0)) > FORMAT_VERSION:
                raise InputError(
                    f"written by a newer btfcap (version {header['version']}); upgrade", path
                )
            if header.get("measured_sha256") != measured_sha256:
                raise InputError("fitted to another measured set", path)
            if mmap_arrays:
                data: Any = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            else:
                f.seek(0)
                data = bytearray(f.read())
        start = _padded(len(lead) + struct.unpack("<Q", lead[len(MAGIC) :])[0])
        roots = []
        for b in header["buffers"]:
            dtype = np.dtype(b["dtype"])
            count = int(np.prod([int(n) for n in b["shape"]], dtype=np.int64))
            roots.append(np.frombuffer(data, dtype, count, start + int(b["offset"])))
        return decode_state(header["state"], roots)
    except InputError:
        raise
    except (OSError, ValueError, KeyError, TypeError, AttributeError, struct.error) as exc:
        raise InputError(
            f"damaged reconstruction-fits file ({type(exc).__name__}: {exc})", path
        ) from None
