"""Long work off the GUI thread (napari's ``thread_worker``, reduced to what btfcap needs).

A worker runs a *generator* on a thread of the global pool: every value it yields that is a
:class:`processing.core.progress.Progress` updates the progress signal, anything else goes out
through ``yielded``; its return value through ``returned``. A plain function works too (it is
wrapped). ``cancel()`` sets the :class:`processing.core.progress.CancelToken` the function was
given (when it takes a ``cancel`` argument) and stops a generator at its next ``yield``.

Signals are emitted from the pool thread and delivered, queued, on the GUI thread.
"""

from __future__ import annotations

import inspect
import traceback
from collections.abc import Callable, Generator
from typing import Any

from PySide6.QtCore import QObject, QRunnable, QThreadPool, Signal

from processing.core.errors import BtfcapError, Cancelled
from processing.core.progress import CancelToken, Progress


class WorkerSignals(QObject):
    started = Signal()
    progress = Signal(object)  # Progress
    yielded = Signal(object)
    returned = Signal(object)
    errored = Signal(str)  # a one-line message for the operator
    finished = Signal()  # always, after returned / errored / cancel


class Worker(QRunnable):
    """Run ``fn(*args, **kwargs)`` (a generator function or a plain one) on the thread pool."""

    def __init__(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
        super().__init__()
        self.setAutoDelete(False)
        self.signals = WorkerSignals()
        self.cancel_token = CancelToken()
        params = inspect.signature(fn).parameters
        if "cancel" in params and "cancel" not in kwargs:
            kwargs["cancel"] = self.cancel_token
        if "progress" in params and "progress" not in kwargs:
            kwargs["progress"] = self.signals.progress.emit
        self._fn, self._args, self._kwargs = fn, args, kwargs
        self.is_running = False
        self.error: str | None = None

    # convenience aliases, napari-style
    @property
    def returned(self):
        return self.signals.returned

    @property
    def errored(self):
        return self.signals.errored

    @property
    def finished(self):
        return self.signals.finished

    @property
    def progress(self):
        return self.signals.progress

    def cancel(self) -> None:
        self.cancel_token.cancel()

    def start(self) -> Worker:
        self.is_running = True
        QThreadPool.globalInstance().start(self)
        return self

    def run(self) -> None:  # on the pool thread
        s = self.signals
        _emit(s.started)
        try:
            result = self._fn(*self._args, **self._kwargs)
            if isinstance(result, Generator):
                result = self._drive(result)
            if not self.cancel_token.cancelled:
                _emit(s.returned, result)
        except Cancelled:
            pass
        except BtfcapError as exc:
            self.error = str(exc)
            _emit(s.errored, self.error)
        except OSError as exc:  # the disk or the permissions, as the CLI says it: not a bug
            self.error = os_error_message(exc)
            _emit(s.errored, self.error)
        except RuntimeError as exc:
            if "deleted" not in str(exc):  # not a window closed under the work: a bug
                traceback.print_exc()
                self.error = f"internal error: {type(exc).__name__}: {exc}"
                _emit(s.errored, self.error)
        except Exception as exc:  # a bug: keep the traceback on stderr, tell the operator
            traceback.print_exc()
            self.error = f"internal error: {type(exc).__name__}: {exc}"
            _emit(s.errored, self.error)
        finally:
            self.is_running = False
            _emit(s.finished)

    def _drive(self, gen: Generator[Any, None, Any]) -> Any:
        while True:
            if self.cancel_token.cancelled:
                gen.close()
                return None
            try:
                value = next(gen)
            except StopIteration as stop:
                return stop.value
            if isinstance(value, Progress):
                _emit(self.signals.progress, value)
            else:
                _emit(self.signals.yielded, value)


def os_error_message(exc: OSError) -> str:
    """``path: what the system said`` (the file the error names, when it names one)."""
    where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
    return f"{where}{exc.strerror or exc}"


def wait_all(timeout_ms: int = 10000) -> bool:
    """Wait for every worker of the pool to end (on exit and in tests)."""
    return QThreadPool.globalInstance().waitForDone(timeout_ms)


def _emit(signal, *args: Any) -> None:
    """Emit, unless the window that would receive it has been closed and deleted meanwhile."""
    try:
        signal.emit(*args)
    except RuntimeError as exc:
        if "deleted" not in str(exc):
            raise


_alive: set[Worker] = set()


def run_worker(
    fn: Callable[..., Any],
    *args: Any,
    on_result: Callable[[Any], None] | None = None,
    on_error: Callable[[str], None] | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    on_finished: Callable[[], None] | None = None,
    **kwargs: Any,
) -> Worker:
    """Start a worker and keep it alive until it has finished; the callbacks run on the GUI
    thread (connect them to slots of objects that outlive the work, or guard them)."""
    w = Worker(fn, *args, **kwargs)
    if on_result is not None:
        w.signals.returned.connect(on_result)
    if on_error is not None:
        w.signals.errored.connect(on_error)
    if on_progress is not None:
        w.signals.progress.connect(on_progress)
    if on_finished is not None:
        w.signals.finished.connect(on_finished)
    _alive.add(w)
    w.signals.finished.connect(lambda: _alive.discard(w))
    return w.start()
