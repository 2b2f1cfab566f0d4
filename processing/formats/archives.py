"""Limits on archives read from outside: what a zip or npz member declares, before it is read.

A zip member's uncompressed size and an ``.npy`` member's shape and dtype are in their headers;
checking them first means a small file that declares gigabytes (a decompression bomb) costs no
memory: it is refused naming the file and the member.
"""

from __future__ import annotations

import mmap
import struct
import zipfile
from pathlib import Path

import numpy as np

from processing.core.errors import InputError

# The largest member a BTF archive holds: a 4096² slice as an 8-bit JPEG is at most ~50 MB;
# btf.json of a dense sampling a few MB.
MAX_MEMBER_BYTES = 256 << 20
MAX_META_BYTES = 64 << 20


def check_member_size(info: zipfile.ZipInfo, path: Path, limit: int = MAX_MEMBER_BYTES) -> None:
    """Refuse a zip member that declares more than ``limit`` bytes uncompressed."""
    if info.file_size > limit:
        raise InputError(
            f"member {info.filename!r} declares {info.file_size / 2**20:.0f} MiB uncompressed, "
            f"more than the {limit / 2**20:.0f} MiB a BTF member may hold; not read",
            path,
        )


def npz_member_headers(path: Path) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """The shape and dtype of every ``.npy`` member of an ``.npz``, read from the members'
    headers alone (a few hundred bytes each, whatever the member's size).

    Raises
    ------
    InputError
        Naming the file: not a zip, or a member whose ``.npy`` header is malformed or holds
        Python objects (never loaded: no pickle).
    """
    out: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                name = info.filename[: -len(".npy")]
                with zf.open(info) as f:
                    try:
                        version = np.lib.format.read_magic(f)
                        if version == (1, 0):
                            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
                        else:
                            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
                    except (ValueError, OSError, EOFError) as exc:
                        raise InputError(
                            f"member {name!r}: not an .npy array ({exc})", path
                        ) from None
                if dtype.hasobject:
                    raise InputError(f"member {name!r} holds Python objects; never loaded", path)
                out[name] = (tuple(int(n) for n in shape), dtype)
    except (zipfile.BadZipFile, EOFError) as exc:
        raise InputError(f"damaged or not an npz file ({exc})", path) from None
    except OSError as exc:  # a permission, a folder, a disk error: the file is not the matter
        raise InputError(f"cannot be read: {exc.strerror or exc}", path) from None
    return out


def declared_bytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    """Bytes an array of ``shape`` and ``dtype`` takes once loaded."""
    n = 1
    for d in shape:
        n *= int(d)
    return n * int(dtype.itemsize)


def mapped_npz_members(path: Path, names: set[str] | None = None) -> dict[str, np.ndarray]:
    """The stored (uncompressed) C-order ``.npy`` members of an ``.npz`` as read-only arrays
    over one memory map of the file, without reading them: processes that map the same file
    share its pages (the page cache) instead of each holding a copy.

    Members named in ``names`` (default: all) that are compressed, Fortran-ordered or hold
    Python objects are left out (read them the usual way). The arrays stay valid after the
    file is removed.

    Raises
    ------
    InputError
        Naming the file: not a zip, a malformed member header, a member that runs past the
        end of the file.
    """
    out: dict[str, np.ndarray] = {}
    try:
        with open(path, "rb") as f, zipfile.ZipFile(f) as zf:
            size = path.stat().st_size
            data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else None
            for info in zf.infolist():
                name = info.filename[: -len(".npy")]
                if not info.filename.endswith(".npy") or (names is not None and name not in names):
                    continue
                if info.compress_type != zipfile.ZIP_STORED or data is None:
                    continue
                local = data[info.header_offset : info.header_offset + 30]
                if len(local) < 30 or local[:4] != b"PK\x03\x04":
                    raise InputError(f"member {name!r}: damaged zip entry", path)
                n_name, n_extra = struct.unpack("<HH", local[26:30])
                start = info.header_offset + 30 + n_name + n_extra
                f.seek(start)
                version = np.lib.format.read_magic(f)
                read = (
                    np.lib.format.read_array_header_1_0
                    if version == (1, 0)
                    else np.lib.format.read_array_header_2_0
                )
                shape, fortran, dtype = read(f)
                if fortran or dtype.hasobject:
                    continue
                offset = f.tell()
                count = int(np.prod(shape, dtype=np.int64))
                if offset + count * dtype.itemsize > min(size, start + info.file_size):
                    raise InputError(f"member {name!r} runs past the end of the file", path)
                out[name] = np.frombuffer(data, dtype, count, offset).reshape(shape)
    except InputError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, struct.error) as exc:
        raise InputError(f"damaged or not an npz file ({exc})", path) from None
    return out
