"""Export: the files a user takes away from a session (docs/design.md, "Files that leave").

:func:`export_bundle` writes the default bundle into ``SESSION/export/`` (or a chosen folder)::

    export/
      btf/                      the full BTF, ``exr`` format (half-float slices + btf.json)
      <session>.btfstats.npz    the compact statistical BTF (``stats`` format, docs/stats_format.md)
      previews/sphere.png       the BTF on a sphere under a key and a fill light (Fig. 12)
      previews/cloth.png        the BTF on a draped cloth under the same lights
      report.html               what was captured, calibration quality, coverage, QA flags,
                                the renders, and the sizes of the full and the stats BTF
      bundle.json               the list of files with their sizes, and provenance

The ``exr`` BTF is copied from ``derived/btf`` when ``btfcap reconstruct`` left a complete one of
the same sampling and size there, made by ``ours`` from this very measured set (its job manifest's
``measured_sha256``: a session processed again, or a BTF of another method, is not copied);
otherwise it is reconstructed by the resumable job of ``btfcap
reconstruct`` (:mod:`processing.jobs.reconstruction`): an interrupted export resumes.
:func:`export_format` writes one format at a time: ``exr``, ``ubo2003``, ``stats`` or ``bundle``.
Long work reports progress (stages ``exr``/``ubo2003``, ``stats``, ``previews``, ``report``) and
polls a cancel token between slices.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.acquire.pipeline import load_measured
from processing.btf.measured import MeasuredSet
from processing.btf.reconstruct import parallax_of, with_parallax
from processing.btf.stats_btf import SUFFIX, write_stats_btf
from processing.core.directions import direction_set
from processing.core.errors import BtfcapError, SessionError
from processing.core.progress import CancelToken, Progress, ProgressCallback, no_progress
from processing.formats.btf_io import open_btf, parse_slice_name, writer_for
from processing.jobs.btf_job import MANIFEST_NAME, read_job_header, read_slice_records
from processing.jobs.reconstruction import reconstruct_measured, session_parallax
from processing.jobs.tasks import MeasuredFile
from processing.outputs.export_report import write_report
from processing.outputs.preview import ReaderSource, auto_exposure, render_previews, to_srgb8
from processing.store.durable import copy_durably, sha256_file, write_bytes_durably
from processing.store.plain_json import check_session_id
from processing.store.session import MANIFEST_NAME as SESSION_MANIFEST

FORMATS: tuple[str, ...] = ("exr", "ubo2003", "stats", "bundle")
DEFAULT_NAMES = {"exr": "btf", "ubo2003": "btf_ubo2003.zip"}
PREVIEW_SIZE = 384


def _session_bits(session: Any) -> tuple[Path, str]:
    return Path(session.path), str(session.id)


def _measured_of(
    session: Any, measured: MeasuredSet | None, parallax: bool | None = None
) -> MeasuredSet:
    # the parallax setting (default: the session's) travels with the measured set; with it on,
    # 'ours' blends every view's own images into its base textures, off the top view's images
    # (base textures) and every slice's statistics are all an export reads
    on = session_parallax(session) if parallax is None else parallax
    images: bool | str = True if on else "stored"
    m = measured if measured is not None else load_measured(session, images=images)
    return with_parallax(m, on)


def provenance_of(session: Any, measured: MeasuredSet | None = None) -> dict[str, Any]:
    """Where an export came from: session id and path, calibration summary, the measured set."""
    cal = session.calibration or {}
    prov: dict[str, Any] = {
        "session_id": str(session.id),
        "session_path": str(session.path),
        "calibration": {
            k: cal.get(k) for k in ("method", "rms_px", "n_used", "coverage", "image_size", "K")
        }
        if cal
        else None,
        "software": "btfcap export",
    }
    if measured is not None:
        prov["measured"] = {"slices": len(measured), "size": measured.size, **measured.meta}
    return prov


def _dir_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _same_sampling(meta: dict[str, Any], lights: np.ndarray, views: np.ndarray) -> bool:
    s = meta.get("sampling") or {}
    try:
        ml = np.asarray(s.get("lights"), dtype=np.float64)
        mv = np.asarray(s.get("views"), dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return (
        ml.shape == lights.shape
        and mv.shape == views.shape
        and np.allclose(ml, lights)
        and np.allclose(mv, views)
    )


def derived_btf(
    session: Any, measured: MeasuredSet, lights: Any, views: Any, method: str = "ours"
) -> Path | None:
    """``derived/btf`` when it is a complete ``exr`` BTF of this sampling, size and parallax
    setting, made by ``method`` from this very measured set, else None.

    The measured set's identity is the sha256 the reconstruction job records for it
    (:func:`made_from`).
    """
    path = Path(session.derived_dir) / "btf"
    if not (path / "btf.json").is_file():
        return None
    try:
        # btf.json alone: a slice damaged or missing since is found, and recomputed, as the
        # folder is copied (write_btf), rather than the whole BTF reconstructed again
        meta = json.loads((path / "btf.json").read_bytes())
        ok = (
            isinstance(meta, dict)
            and meta.get("complete") is True
            and int(meta.get("size") or 0) == int(measured.size)
            and _same_sampling(meta, direction_set(lights), direction_set(views))
            and (meta.get("provenance") or {}).get("parallax", True) is parallax_of(measured)
        )
    except (OSError, ValueError, TypeError, AttributeError):
        return None
    header = read_job_header(path)
    if not ok or header.get("method") != method:
        return None
    return path if made_from(path, measured) else None


def made_from(folder: str | Path, measured: MeasuredSet) -> bool:
    """Whether the reconstruction job in ``folder`` was made from this very measured set (the
    sha256 its manifest records for the set; False where it records none).

    The set is saved once into a temporary folder to compare: seconds, against the minutes of
    a reconstruction that a stale copy would otherwise stand in for.
    """
    recorded = read_job_header(Path(folder)).get("measured_sha256")
    if not isinstance(recorded, str):
        return False
    with tempfile.TemporaryDirectory(prefix="btfcap-export-") as tmp:
        digest = MeasuredFile.save(with_parallax(measured, parallax_of(measured)), tmp).digest
    return digest == recorded


def _recorded_digests(folder: Path) -> dict[str, str]:
    """Slice file name -> the sha256 the reconstruction job journalled for it (its last line)."""
    return {
        name: rec["sha256"]
        for name, rec in read_slice_records(folder).items()
        if isinstance(rec.get("sha256"), str)
    }


def _is_slice(name: str) -> bool:
    return name.endswith(".exr") and parse_slice_name(name) is not None


def _damaged(recorded: dict[str, str], found: dict[str, str | None]) -> list[str]:
    """The slices whose sha256 as ``found`` (file name -> sha256) is not the one ``recorded``,
    then those recorded and not found."""
    return [n for n, d in found.items() if recorded.get(n) != d] + sorted(
        n for n in recorded if n not in found
    )


def _copy_exr(
    src: Path, dst: Path, report: ProgressCallback, cancel: CancelToken | None
) -> list[str]:
    """Copy the ``exr`` BTF ``src`` (a reconstruction job's folder) to ``dst``; the names of the
    slices whose bytes are not those the job journalled, or that are missing (damaged since:
    the caller repairs them and copies them again)."""
    if dst.resolve() == src.resolve():
        return _damaged_slices(src)
    files = sorted(p for p in src.iterdir() if p.is_file() and not p.name.startswith("."))
    dst.mkdir(parents=True, exist_ok=True)
    report(Progress("exr", 0, len(files), f"copying {src}"))
    found: dict[str, str | None] = {}
    for k, f in enumerate(files):
        if cancel is not None:
            cancel.raise_if_cancelled()
        digest = _copy_file(f, dst)
        if _is_slice(f.name):
            found[f.name] = digest
        report(Progress("exr", k + 1, len(files)))
    return _damaged(_recorded_digests(src), found)


def _copy_file(f: Path, dst: Path) -> str:
    """Copy ``f`` into the folder ``dst`` durably; its sha256."""
    try:
        return copy_durably(f, dst / f.name)[0]
    except OSError as e:
        raise BtfcapError(f"cannot copy {f.name}: {e.strerror or e}", dst) from e


def _damaged_slices(folder: Path) -> list[str]:
    """The slices of a reconstruction job's folder whose bytes are not those it journalled, or
    that it journalled and are missing."""
    found = {
        p.name: sha256_file(p)
        for p in sorted(folder.iterdir())
        if p.is_file() and _is_slice(p.name)
    }
    return _damaged(_recorded_digests(folder), found)


def _repair(
    folder: Path,
    measured: MeasuredSet,
    damaged: list[str],
    *,
    workers: int | None,
    scheduler: str | None,
    device: str,
    report: ProgressCallback,
    cancel: CancelToken | None,
) -> None:
    """Recompute the ``damaged`` slices of ``derived/btf`` by resuming the job that made it (its
    own sampling, method, parallax setting and provenance, so the folder is as it was made)."""
    header = read_job_header(folder)
    try:
        lights = np.asarray(header["lights"], dtype=float).reshape(-1, 2)
        views = np.asarray(header["views"], dtype=float).reshape(-1, 2)
        method = str(header["method"])
    except (KeyError, TypeError, ValueError):
        raise BtfcapError(
            f"{damaged[0]} does not match its checksum and {MANIFEST_NAME} does not say how it "
            "was made: run btfcap reconstruct again",
            folder,
        ) from None
    try:
        provenance = json.loads((folder / "btf.json").read_bytes()).get("provenance")
    except (OSError, ValueError, AttributeError):
        provenance = None
    report(Progress("exr", 0, len(damaged), f"recomputing {len(damaged)} damaged slices"))

    def relabel(p: Progress) -> None:
        report(Progress("exr", p.done, p.total, p.message))

    reconstruct_measured(
        measured, folder, fmt="exr", lights=lights, views=views, method=method,
        parallax=bool(header.get("parallax", True)), provenance=provenance, workers=workers,
        scheduler=scheduler, device=device, progress=relabel, cancel=cancel,
    )  # fmt: skip
    still = _damaged_slices(folder)
    if still:
        raise BtfcapError(
            f"{still[0]} does not match its checksum in {MANIFEST_NAME} after it was recomputed",
            folder,
        )


def write_btf(
    measured: MeasuredSet,
    fmt: str,
    out: str | Path,
    *,
    lights: Any = "bonn81",
    views: Any = "bonn81",
    provenance: dict[str, Any] | None = None,
    source: str | Path | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    device: str = "cpu",
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> Path:
    """Write a full BTF (``exr`` or ``ubo2003``) of ``measured``'s reconstruction to ``out``.

    Parameters
    ----------
    source : path, optional
        An existing ``exr`` BTF of the same sampling: copied (``exr``) or transcoded
        (``ubo2003``) slice by slice instead of reconstructing.
    workers, scheduler, device
        Where the slices are reconstructed (the resumable job of ``btfcap reconstruct``:
        :func:`processing.jobs.reconstruction.reconstruct_measured`; default all local cores).
    """
    if fmt not in ("exr", "ubo2003"):
        raise ValueError(f"write_btf writes exr or ubo2003, not {fmt!r}")
    report = progress or no_progress
    out = Path(out)
    ls, vs = direction_set(lights), direction_set(views)
    if source is not None:
        # a slice of the reconstruction damaged since (a disk error, an edit) is recomputed
        # by the job that made it, not copied into the export
        source = Path(source)
        if fmt == "exr":
            damaged = _copy_exr(source, out, report, cancel)
        else:
            damaged = _damaged_slices(source)
        if damaged:
            _repair(
                source, measured, damaged, workers=workers, scheduler=scheduler, device=device,
                report=report, cancel=cancel,
            )  # fmt: skip
            if fmt == "exr" and out.resolve() != source.resolve():
                for name in [*damaged, MANIFEST_NAME, "btf.json"]:
                    _copy_file(source / name, out)
        if fmt == "exr":
            return out
    if source is None:

        def relabel(p: Progress) -> None:
            report(Progress(fmt, p.done, p.total, p.message))

        reconstruct_measured(
            measured, out, fmt=fmt, lights=ls, views=vs, workers=workers, scheduler=scheduler,
            device=device, provenance=provenance, progress=relabel, cancel=cancel,
        )  # fmt: skip
        return out
    kw = {"size": measured.size, "lights": ls, "views": vs, "provenance": provenance}
    with writer_for(fmt, out, **kw) as writer, open_btf(source) as r:
        report(Progress(fmt, 0, len(r.pairs), f"transcoding {source}"))
        for k, p in enumerate(r.pairs):
            if cancel is not None:
                cancel.raise_if_cancelled()
            writer.write(*p, r.read(*p))
            report(Progress(fmt, k + 1, len(r.pairs)))
    return out


def render_preview_pngs(
    btf_path: str | Path, out_dir: str | Path, size: int = PREVIEW_SIZE
) -> dict[str, Any]:
    """Render the sphere and cloth previews of a BTF file into ``out_dir`` as sRGB PNGs.

    One display exposure for both (:func:`processing.outputs.preview.auto_exposure` of the two
    renders together), so they compare; it is returned under the key ``"exposure"`` as a float.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    with open_btf(btf_path) as reader:
        tex = min(int(reader.size), 128)
        images = render_previews(ReaderSource(reader, tex_size=tex), size, background=0.02)
    exposure = auto_exposure(np.concatenate([im.reshape(-1, 3) for im in images.values()])[None])
    for name, img in images.items():
        p = out_dir / f"{name}.png"
        rgb8 = to_srgb8(img, exposure)
        ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
        if not ok:
            raise BtfcapError("PNG encoding failed", p)
        write_bytes_durably(p, buf.tobytes())
        paths[name] = p
    return {**paths, "exposure": exposure}


def stats_path(session: Any, folder: str | Path) -> Path:
    """The stats BTF named after the session in ``folder``: ``folder/<id>.btfstats.npz``.

    Raises
    ------
    SessionError
        Naming the session's ``session.json`` when its id is not one plain file-name
        component: the file would land outside ``folder``.
    """
    folder = Path(folder)
    manifest = Path(session.path) / SESSION_MANIFEST
    name = check_session_id(session.id, manifest) + SUFFIX
    path = folder / name
    if path.parent != folder or path.name != name:
        raise SessionError(f"id {session.id!r} would name a file outside {folder}", manifest)
    return path


def default_output(session: Any, fmt: str) -> Path:
    """Where :func:`export_format` writes ``fmt`` when no ``out`` is given (always inside
    ``SESSION/export/``; SessionError for a session id that would lead out of it)."""
    export_dir = Path(session.export_dir)
    if fmt == "bundle":
        return export_dir
    if fmt == "stats":
        return stats_path(session, export_dir)
    return export_dir / DEFAULT_NAMES[fmt]


def export_format(
    session: Any,
    fmt: str,
    out: str | Path | None = None,
    *,
    measured: MeasuredSet | None = None,
    lights: Any = "bonn81",
    views: Any = "bonn81",
    workers: int | None = None,
    scheduler: str | None = None,
    device: str = "cpu",
    parallax: bool | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> dict[str, Any]:
    """Export one docs/design.md format of a processed session.

    Parameters
    ----------
    session : processing.store.session.Session
        A processed session (``derived/measured.npz``), open read-only or not.
    fmt : str
        ``exr``, ``ubo2003``, ``stats`` or ``bundle`` (see :func:`export_bundle`).
    out : path, optional
        Default: ``SESSION/export/btf`` (exr), ``SESSION/export/btf_ubo2003.zip``,
        ``SESSION/export/<session id>.btfstats.npz``, ``SESSION/export/`` (bundle).
    measured : MeasuredSet, optional
        The measured slices (default: the session's, from
        :func:`processing.acquire.pipeline.load_measured`).
    lights, views : str or (N, 2)
        The output sampling (default bonn81 × bonn81).
    workers, scheduler, device
        Where a BTF that ``derived/`` does not hold is reconstructed (as ``btfcap
        reconstruct``: default all local cores).
    parallax : bool, optional
        Whether the reconstruction reproduces parallax (default: the session's setting).

    Returns
    -------
    dict
        ``format``, ``out`` (path), ``bytes`` (size on disk) and, for ``bundle``, its files.

    Raises
    ------
    ValueError
        An unknown format.
    SessionError
        A session that has not been processed.
    Cancelled
        When ``cancel`` is set.
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r} (known: {', '.join(FORMATS)})")
    if fmt == "bundle":
        return export_bundle(
            session, out, measured=measured, lights=lights, views=views, workers=workers,
            scheduler=scheduler, device=device, parallax=parallax, progress=progress,
            cancel=cancel,
        )  # fmt: skip
    m = _measured_of(session, measured, parallax)
    export_dir = Path(session.export_dir)
    prov = provenance_of(session, m)
    report = progress or no_progress
    if fmt == "stats":
        path = Path(out) if out is not None else stats_path(session, export_dir)
        report(Progress("stats", 0, 1, "writing the stats BTF"))
        write_stats_btf(m, path, prov, lights=lights, views=views)
        report(Progress("stats", 1, 1))
    else:
        path = Path(out) if out is not None else export_dir / DEFAULT_NAMES[fmt]
        src = derived_btf(session, m, lights, views)
        write_btf(
            m, fmt, path, lights=lights, views=views, provenance=prov, source=src,
            workers=workers, scheduler=scheduler, device=device, progress=report, cancel=cancel,
        )  # fmt: skip
    return {"format": fmt, "out": str(path), "bytes": _dir_bytes(path)}


def export_bundle(
    session: Any,
    out: str | Path | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    *,
    measured: MeasuredSet | None = None,
    lights: Any = "bonn81",
    views: Any = "bonn81",
    workers: int | None = None,
    scheduler: str | None = None,
    device: str = "cpu",
    parallax: bool | None = None,
    preview_size: int = PREVIEW_SIZE,
) -> dict[str, Any]:
    """Write the default export bundle (see the module docstring) into ``out``.

    Parameters
    ----------
    session : processing.store.session.Session
        A processed session.
    out : path, optional
        The bundle folder (default ``SESSION/export``); created if needed, files of the same
        names replaced.
    measured, lights, views, workers, scheduler, device, parallax
        As :func:`export_format`.
    preview_size : int
        Side of the preview renders in pixels.

    Returns
    -------
    dict
        ``format`` ("bundle"), ``out``, ``files`` (name → path), ``sizes`` (``exr_bytes``,
        ``stats_bytes``, ``ratio``), ``report`` (path of report.html).
    """
    report = progress or no_progress
    m = _measured_of(session, measured, parallax)
    out = Path(out) if out is not None else Path(session.export_dir)
    out.mkdir(parents=True, exist_ok=True)
    prov = provenance_of(session, m)
    src = derived_btf(session, m, lights, views)
    exr = write_btf(
        m, "exr", out / "btf", lights=lights, views=views, provenance=prov, source=src,
        workers=workers, scheduler=scheduler, device=device, progress=report,
        cancel=cancel,
    )  # fmt: skip
    if cancel is not None:
        cancel.raise_if_cancelled()
    report(Progress("stats", 0, 1, "writing the stats BTF"))
    stats = write_stats_btf(m, stats_path(session, out), prov, lights=lights, views=views)
    report(Progress("stats", 1, 1))
    if cancel is not None:
        cancel.raise_if_cancelled()
    report(Progress("previews", 0, 2, "rendering the sphere and the cloth"))
    previews = render_preview_pngs(exr, out / "previews", preview_size)
    exposure = float(previews.pop("exposure"))
    report(Progress("previews", 2, 2))
    sizes: dict[str, Any] = {"exr_bytes": _dir_bytes(exr), "stats_bytes": _dir_bytes(stats)}
    sizes["ratio"] = sizes["exr_bytes"] / max(1, sizes["stats_bytes"])
    sizes["exr_slices"] = len(direction_set(lights)) * len(direction_set(views))
    sizes["exr_copied_from_derived"] = src is not None
    sizes["preview_exposure"] = exposure
    report(Progress("report", 0, 1, "writing report.html"))
    files = {"btf": exr, "stats": stats, **{f"preview_{k}": v for k, v in previews.items()}}
    html_path = write_report(session, m, out, files=files, sizes=sizes, provenance=prov)
    files["report"] = html_path
    manifest = {
        "format": "btfcap-export-bundle",
        "version": 1,
        "session_id": str(session.id),
        "files": {
            k: {"path": str(Path(v).relative_to(out)), "bytes": _dir_bytes(Path(v))}
            for k, v in files.items()
        },  # fmt: skip
        "sizes": sizes,
        "provenance": prov,
    }
    write_bytes_durably(out / "bundle.json", json.dumps(manifest, indent=1, default=str).encode())
    files["manifest"] = out / "bundle.json"
    report(Progress("report", 1, 1))
    return {
        "format": "bundle",
        "out": str(out),
        "files": {k: str(v) for k, v in files.items()},
        "sizes": sizes,
        "report": str(html_path),
        "bytes": _dir_bytes(out),
    }
