"""The Process page's model (Qt-free): calibrate, process and reconstruct a session, with
progress per stage, a log, cancel and resume.

:meth:`ProcessModel.run` is one blocking call that the GUI runs on a worker (the CLI commands do
the same stages one by one). Resume: calibration is kept when the session has one (unless
``recalibrate``); ``processing.acquire.pipeline.process`` skips every shot that is up to date; the
reconstruction keeps the slices an interrupted run left in ``derived/btf`` (its ``btf.json`` lists
them) and computes only the others.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from processing.acquire.derived_records import read_object
from processing.core.errors import InputError
from processing.core.progress import CancelToken, Progress, ProgressCallback, no_progress

STAGES = ("calibrate", "process", "reconstruct")
# the stages that processing.acquire.pipeline.process reports, shown under "process"
PROCESS_SUBSTAGES = ("geometry", "lights", "colour", "maps", "slices", "statistics")


@dataclass
class StageResult:
    stage: str
    status: str  # "done", "skipped", "failed", "cancelled"
    message: str = ""
    details: dict[str, Any] = field(default_factory=dict)


def stage_of(progress_stage: str) -> str:
    """The page's stage (a progress bar) for a progress snapshot's stage name."""
    if progress_stage in PROCESS_SUBSTAGES:
        return "process"
    return progress_stage


class ProcessModel:
    """Runs the stages of one session.

    Parameters
    ----------
    session : processing.store.session.Session
        Open for writing.
    sampling : str
        Output directions of the reconstruction (``bonn81`` by default, ``paper13`` for a
        quick look).
    size : int
        Slice size for processing (texels).
    """

    def __init__(self, session: Any, sampling: str = "bonn81", size: int = 512) -> None:
        self.session = session
        self.sampling = sampling
        self.size = int(size)
        self.results: list[StageResult] = []

    def processed_size(self) -> int | None:
        """The slice size the session was processed at (from derived/measured.npz), or None
        when it has not been processed.

        Raises
        ------
        InputError
            Naming derived/measured.npz, when it is there and cannot be read or is not what
            'process' writes (cut short, replaced): the process stage makes it again.
        """
        path = Path(self.session.derived_dir) / "measured.npz"
        try:
            if not path.exists():
                return None
            with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
                size = json.loads(str(z["header"][()]))["size"]
        except (OSError, ValueError, KeyError, TypeError, IndexError, zipfile.BadZipFile) as exc:
            raise InputError(
                f"cannot be read ({type(exc).__name__}: {exc}); run the process stage again",
                path,
            ) from None
        if not isinstance(size, int) or isinstance(size, bool) or size < 1:
            raise InputError(
                f"holds no slice size (got {size!r}); run the process stage again", path
            )
        return size

    def state(self) -> dict[str, str]:
        """What is done already: stage -> "done" / "partial" / "to do" (a damaged measured.npz
        is "to do"; a BTF with slices missing or cut short since is "partial")."""
        s = self.session
        out = {"calibrate": "done" if s.calibration else "to do"}
        try:
            out["process"] = "to do" if self.processed_size() is None else "done"
        except InputError:
            out["process"] = "to do"
        btf = Path(s.derived_dir) / "btf"
        meta = _btf_meta(btf)
        if (
            meta is not None
            and meta.get("complete") is True
            and isinstance(meta.get("pairs"), list)
            and not changed_slices(btf)
        ):
            out["reconstruct"] = "done"
        elif meta is not None or journalled_slices(btf):
            out["reconstruct"] = "partial"  # an interrupted job: the next run resumes it
        else:
            out["reconstruct"] = "to do"
        return out

    def run(
        self,
        stages: tuple[str, ...] = STAGES,
        progress: ProgressCallback | None = None,
        cancel: CancelToken | None = None,
        *,
        recalibrate: bool = False,
        log: Callable[[str], None] | None = None,
    ) -> list[StageResult]:
        """Run ``stages`` in order; stop at the first that fails or is cancelled.

        Progress snapshots keep their stage names (``calibrate``; ``geometry``, ``lights``,
        ``maps``, ``slices``, ``statistics`` for processing; ``reconstruct``); :func:`stage_of`
        maps them to the page's bars. Log lines go to ``log`` and, as messages, into the progress.
        """
        from processing.core.errors import BtfcapError, Cancelled

        report = progress or no_progress
        say = log or (lambda _m: None)
        self.results = []
        for st in stages:
            if st not in STAGES:
                raise ValueError(f"unknown stage {st!r} (known: {', '.join(STAGES)})")
        for st in stages:
            try:
                if cancel is not None:
                    cancel.raise_if_cancelled()
                res = getattr(self, f"_{st}")(report, cancel, say, recalibrate)
            except Cancelled:
                res = StageResult(st, "cancelled", "cancelled: what is done is kept; run again "
                                  "to resume")  # fmt: skip
            except BtfcapError as exc:
                res = StageResult(st, "failed", str(exc))
            say(f"{st}: {res.status}{' — ' + res.message if res.message else ''}")
            report(Progress(st, 1, 1, f"{res.status}: {res.message}"))
            self.results.append(res)
            if res.status in ("failed", "cancelled"):
                break
        return self.results

    # ------------------------------------------------------------------ stages
    def _calibrate(self, report, cancel, say, recalibrate) -> StageResult:
        from processing.acquire.pipeline import calibrate

        cal = self.session.calibration
        if cal and not recalibrate:
            return StageResult("calibrate", "skipped", f"kept: RMS {cal.get('rms_px', 0):.3f} px")
        say("calibrate: detecting checkerboards")
        d = calibrate(self.session, progress=report)
        return StageResult(
            "calibrate", "done", f"RMS {d['rms_px']:.3f} px, {d['n_used']} photos", d
        )

    def _process(self, report, cancel, say, recalibrate) -> StageResult:
        from processing.acquire.pipeline import process

        say("process: lights, flash power, rectification, statistics")

        def relay(p: Progress) -> None:
            report(p)

        res = process(self.session, relay, cancel, size=self.size)
        msg = (
            f"{res['slices']} slices ({res['views']} views) from {res['shots']} shots; "
            f"{res['shots_flagged']} flagged"
        )
        return StageResult("process", "done", msg, res)

    def _reconstruct(self, report, cancel, say, recalibrate) -> StageResult:
        from processing.acquire.pipeline import load_measured
        from processing.core.directions import direction_set
        from processing.jobs.reconstruction import reconstruct_measured
        from processing.outputs.export import made_from

        # as 'btfcap reconstruct': every view's images, which 'ours' blends into its bases
        measured = load_measured(self.session)
        out = Path(self.session.derived_dir) / "btf"
        sampling = direction_set(self.sampling)
        lights = views = sampling
        prov = {"session_id": self.session.id, "software": "btfcap gui", "sampling": self.sampling}
        meta = _btf_meta(out)
        complete = (
            meta is not None
            and meta.get("complete") is True
            and meta.get("size") == measured.size
            and isinstance(meta.get("pairs"), list)
            and len(meta["pairs"]) >= len(sampling) ** 2
        )
        changed = changed_slices(out) if complete else []
        replace = False
        if complete and not changed:
            if made_from(out, measured):
                return StageResult("reconstruct", "skipped", f"complete in {out}")
            # the shots were processed again since (or it came from elsewhere): not this set's
            say(f"reconstruct: {out} was made from another measured set (the shots processed"
                " before): reconstructing it from the current one")  # fmt: skip
            replace = True
        how: dict[str, Any] = {}
        made = _job_made(out) if changed else None
        if changed:
            say(f"reconstruct: {len(changed)} slices missing or cut short since, e.g."
                f" {changed[0]}: computing them again")  # fmt: skip
        if made is not None and meta is not None:
            # resumed as the job that made it: it checks every slice and redoes those
            lights, views = made["lights"], made["views"]
            how = {"method": made["method"], "parallax": made["parallax"]}
            if isinstance(meta.get("provenance"), dict):
                prov = meta["provenance"]
        done = journalled_slices(out)
        if done:
            say(f"reconstruct: resuming, {done} of {len(lights) * len(views)} slices already"
                " written")  # fmt: skip
        # the job of 'btfcap reconstruct': local workers, an interrupted run resumes
        job = reconstruct_measured(
            measured, out, lights=lights, views=views, provenance=prov, progress=report,
            cancel=cancel, replace=replace, **how,
        )  # fmt: skip
        return StageResult("reconstruct", "done", f"{job.slices} slices in {out}")


def journalled_slices(folder: Path) -> int:
    """How many slices an interrupted reconstruction job in ``folder`` has journalled."""
    from processing.jobs.btf_job import MANIFEST_NAME

    try:
        lines = (folder / MANIFEST_NAME).read_bytes().splitlines()
    except OSError:
        return 0
    return sum(1 for line in lines if b'"kind": "slice"' in line)


def changed_slices(folder: Path) -> list[str]:
    """The slice files a reconstruction job in ``folder`` journalled that are missing or not
    of the size journalled (cut short, replaced since): a look at their sizes alone; the job
    checks every slice's sha256 when it resumes."""
    from processing.jobs.btf_job import read_slice_records

    changed = []
    for name, rec in read_slice_records(folder).items():
        if not isinstance(rec.get("bytes"), int):
            continue
        try:
            size = (folder / name).stat().st_size
        except OSError:
            size = None
        if size != rec["bytes"]:
            changed.append(name)
    return changed


def _job_made(folder: Path) -> dict[str, Any] | None:
    """How the job in ``folder`` was made, from its manifest's first line (``lights``,
    ``views``, ``method``, ``parallax``), or None without a readable one."""
    from processing.jobs.btf_job import read_job_header

    head = read_job_header(folder)
    try:
        return {
            "lights": np.asarray(head["lights"], dtype=np.float64).reshape(-1, 2),
            "views": np.asarray(head["views"], dtype=np.float64).reshape(-1, 2),
            "method": str(head["method"]),
            "parallax": bool(head.get("parallax", True)),
        }
    except (ValueError, KeyError, TypeError, AttributeError):
        return None


def _btf_meta(path: Path) -> dict[str, Any] | None:
    return read_object(path / "btf.json")
