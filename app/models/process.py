"""The Process page's model (Qt-free): calibrate, process and reconstruct a session, with
progress per stage, a log, cancel and resume.

:meth:`ProcessModel.run` is one blocking call that the GUI runs on a worker (the CLI commands do
the same stages one by one). Resume: calibration is kept when the session has one (unless
``recalibrate``); ``processing.acquire.pipeline.process`` skips every shot that is up to date; the
reconstruction keeps the slices an interrupted run left in ``derived/btf`` (its ``btf.json`` lists
them) and computes only the others.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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
        """The slice size the session was processed at (from derived/measured.npz), or None."""
        import json

        import numpy as np

        path = Path(self.session.derived_dir) / "measured.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                return int(json.loads(str(z["header"][()]))["size"])
        except (OSError, ValueError, KeyError):
            return None

    def state(self) -> dict[str, str]:
        """What is done already: stage -> "done" / "partial" / "to do"."""
        s = self.session
        out = {"calibrate": "done" if s.calibration else "to do"}
        out["process"] = "done" if (Path(s.derived_dir) / "measured.npz").is_file() else "to do"
        btf = Path(s.derived_dir) / "btf"
        meta = _btf_meta(btf)
        if meta is not None and meta.get("complete"):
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

        # as 'btfcap reconstruct': every view's images, which 'ours' blends into its bases
        measured = load_measured(self.session)
        out = Path(self.session.derived_dir) / "btf"
        sampling = direction_set(self.sampling)
        meta = _btf_meta(out)
        if (
            meta is not None
            and meta.get("complete")
            and meta.get("size") == measured.size
            and len(meta.get("pairs", [])) >= len(sampling) ** 2
        ):
            return StageResult("reconstruct", "skipped", f"complete in {out}")
        done = journalled_slices(out)
        if done:
            say(f"reconstruct: resuming, {done} of {len(sampling) ** 2} slices already written")
        prov = {"session_id": self.session.id, "software": "btfcap gui", "sampling": self.sampling}
        # the job of 'btfcap reconstruct': local workers, an interrupted run resumes
        job = reconstruct_measured(
            measured, out, lights=sampling, views=sampling, provenance=prov, progress=report,
            cancel=cancel,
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


def _btf_meta(path: Path) -> dict[str, Any] | None:
    import json

    try:
        return json.loads((path / "btf.json").read_text())
    except (OSError, ValueError):
        return None
