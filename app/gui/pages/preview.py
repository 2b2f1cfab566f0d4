"""Preview: pick ω_i and ω_v on two hemispheres (or type them) and see the reconstructed slice
beside the nearest measured slice and the ``top_view`` and ``brdf_modulated`` baselines; the BTF
on a sphere and a draped cloth under a key and a fill light, re-rendered when the lights move.
A view of :class:`app.models.preview.PreviewModel`; reconstruction and rendering run on workers
and only the latest request is shown."""

from __future__ import annotations

from typing import Any

import numpy as np
from PySide6.QtCore import Signal
from PySide6.QtWidgets import (
    QDoubleSpinBox,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QVBoxLayout,
    QWidget,
)

from app.gui.pages.base import Page
from app.gui.widgets.disks import HemispherePicker
from app.gui.widgets.image_view import ImageView
from app.models.app_state import AppEvent, AppState
from app.models.preview import PreviewModel
from processing.core.color import linear_to_srgb8

_PANELS = (
    ("ours", "Reconstructed (ours)"),
    ("nearest", "Nearest measured slice"),
    ("top_view", "Baseline: top_view"),
    ("brdf_modulated", "Baseline: brdf_modulated"),
)


def _spin(maximum: float, suffix: str = "°") -> QDoubleSpinBox:
    s = QDoubleSpinBox()
    s.setRange(0.0, maximum)
    s.setDecimals(1)
    s.setSuffix(suffix)
    s.setKeyboardTracking(False)
    s.setWrapping(maximum > 90)
    return s


class _DirectionBox(QGroupBox):
    """A hemisphere picker with θ and φ boxes beside it; ``changed(θ, φ)``."""

    changed = Signal(float, float)

    def __init__(self, title: str, theta: float, phi: float) -> None:
        super().__init__(title)
        lay = QVBoxLayout(self)
        self.picker = HemispherePicker(title)
        lay.addWidget(self.picker, 1)
        row = QHBoxLayout()
        self.theta, self.phi = _spin(90.0), _spin(359.9)
        row.addWidget(QLabel("θ"))
        row.addWidget(self.theta)
        row.addWidget(QLabel("φ"))
        row.addWidget(self.phi)
        lay.addLayout(row)
        self.set(theta, phi)
        self.picker.picked.connect(self._picked)
        self.theta.valueChanged.connect(self._typed)
        self.phi.valueChanged.connect(self._typed)

    def set(self, theta: float, phi: float) -> None:
        for w in (self.theta, self.phi):
            w.blockSignals(True)
        self.theta.setValue(theta)
        self.phi.setValue(phi % 360.0)
        for w in (self.theta, self.phi):
            w.blockSignals(False)
        self.picker.set_direction(theta, phi)

    def value(self) -> tuple[float, float]:
        return (self.theta.value(), self.phi.value())

    def _picked(self, theta: float, phi: float) -> None:
        self.set(theta, phi)
        self.changed.emit(theta, phi)

    def _typed(self, *_: Any) -> None:
        t, p = self.value()
        self.picker.set_direction(t, p)
        self.changed.emit(t, p)


class PreviewPage(Page):
    """The Preview step. ``slices_ready(dict)`` and ``renders_ready(dict)`` when shown."""

    title = "Preview"
    slices_ready = Signal(object)
    renders_ready = Signal(object)
    model_ready = Signal(object)

    def __init__(self, state: AppState, parent: QWidget | None = None) -> None:
        super().__init__(state, parent)
        self.model: PreviewModel | None = None
        self._session: Any = None
        self._slice_req = 0
        self._render_req = 0
        self._busy = {"slices": False, "renders": False}
        self._again = {"slices": False, "renders": False}
        self.set_hint("Process the session first; then pick directions to preview the BTF.")
        top = QHBoxLayout()
        self.light_box = _DirectionBox("Light ω_i", 30.0, 0.0)
        self.view_box = _DirectionBox("View ω_v", 0.0, 0.0)
        top.addWidget(self.light_box, 1)
        top.addWidget(self.view_box, 1)
        grid = QGridLayout()
        self.views: dict[str, ImageView] = {}
        self.captions: dict[str, QLabel] = {}
        for k, (key, title) in enumerate(_PANELS):
            v = ImageView(placeholder=title)
            v.setMinimumSize(180, 180)
            cap = QLabel(title)
            cap.setWordWrap(True)
            grid.addWidget(v, 0, k)
            grid.addWidget(cap, 1, k)
            self.views[key], self.captions[key] = v, cap
        for k in range(len(_PANELS)):
            grid.setColumnStretch(k, 1)
        grid.setRowStretch(0, 1)
        top.addLayout(grid, 4)
        self.body.addLayout(top, 1)
        bottom = QHBoxLayout()
        self.key_box = _DirectionBox("Key light (around the camera axis)", 50.0, 135.0)
        self.fill_box = _DirectionBox("Fill light", 60.0, 350.0)
        bottom.addWidget(self.key_box, 1)
        bottom.addWidget(self.fill_box, 1)
        self.sphere = ImageView(placeholder="Sphere")
        self.cloth = ImageView(placeholder="Draped cloth")
        for w in (self.sphere, self.cloth):
            w.setMinimumSize(240, 240)
            bottom.addWidget(w, 2)
        self.body.addLayout(bottom, 1)
        self.render_label = QLabel("")
        self.body.addWidget(self.render_label)
        self.light_box.changed.connect(lambda t, p: self.set_directions(light=(t, p)))
        self.view_box.changed.connect(lambda t, p: self.set_directions(view=(t, p)))
        self.key_box.changed.connect(lambda t, p: self.set_lights(key=(t, p)))
        self.fill_box.changed.connect(lambda t, p: self.set_lights(fill=(t, p)))
        self.listen(AppEvent.SESSION, lambda _s: self._drop_model())
        self.listen(AppEvent.PROCESSED, lambda _r: self._drop_model())

    # ------------------------------------------------------------------ model
    def _drop_model(self) -> None:
        if self.model is not None:
            self.model.close()
        self.model = None
        self._session = None
        if self.isVisible():
            self.on_show()

    def on_show(self) -> None:
        s = self.state.session
        if s is None:
            self.set_hint("Open a session first (Setup page).")
            return
        if self.model is not None and self._session is s:
            return
        self._session = s
        self.set_hint("Loading the measured slices…")
        self.work(PreviewModel.for_session, s, on_result=self.set_model)

    def set_model(self, model: PreviewModel) -> None:
        """Show ``model`` (also how tests and other faces hand one in)."""
        if self.model is not None and self.model is not model:
            self.model.close()
        self.model = model
        self.light_box.picker.marks = [s.light for s in model.measured.slices]
        self.view_box.picker.marks = list(model.measured.view_directions().values())
        model.set_light(*self.light_box.value())
        model.set_view(*self.view_box.value())
        model.set_key(*self.key_box.value())
        model.set_fill(*self.fill_box.value())
        src = (
            "the reconstructed BTF in derived/btf" if model.btf_path else "on-demand reconstruction"
        )
        self.set_hint(
            f"{len(model.measured)} measured slices of {model.measured.size} px. Click the "
            f"hemispheres or type angles. Renders use {src}."
        )
        self.model_ready.emit(model)
        self._request("slices")
        self._request("renders")

    def set_directions(self, light=None, view=None) -> None:
        if self.model is None:
            return
        try:
            if light is not None:
                self.model.set_light(*light)
                self.light_box.set(*self.model.light)
            if view is not None:
                self.model.set_view(*view)
                self.view_box.set(*self.model.view)
        except ValueError as exc:
            self.error(str(exc))
            return
        self._request("slices")

    def set_lights(self, key=None, fill=None) -> None:
        if self.model is None:
            return
        try:
            if key is not None:
                self.model.set_key(*key)
                self.key_box.set(*self.model.key)
            if fill is not None:
                self.model.set_fill(*fill)
                self.fill_box.set(*self.model.fill)
        except ValueError as exc:
            self.error(str(exc))
            return
        self._request("renders")

    # ------------------------------------------------------------------ work
    def _request(self, what: str) -> None:
        """One computation of each kind at a time; a request while one runs is coalesced into
        a single rerun with the latest directions."""
        if self._busy[what]:
            self._again[what] = True
            return
        model = self.model
        if model is None:
            return
        self._busy[what] = True
        self._again[what] = False
        fn = model.slices if what == "slices" else model.renders
        show = self._show_slices if what == "slices" else self._show_renders
        self.work(fn, on_result=show, on_finished=lambda w=what: self._finished(w))

    def _finished(self, what: str) -> None:
        self._busy[what] = False
        if self._again[what]:
            self._request(what)

    def _show_slices(self, out: dict) -> None:
        ref = out["ours"]
        p = float(np.percentile(ref, 99.5)) if ref.size else 1.0
        exposure = 0.95 / p if p > 0 else 1.0
        for key, _title in _PANELS:
            img = out.get(key)
            if img is None:
                self.views[key].set_image(None)
                continue
            self.views[key].set_image(linear_to_srgb8(img * np.float32(exposure)), keep_view=True)
        lt, lp = self.model.light if self.model else (0, 0)
        vt, vp = self.model.view if self.model else (0, 0)
        self.captions["ours"].setText(f"Reconstructed (ours) at ω_i ({lt:.0f}°, {lp:.0f}°), "
                                      f"ω_v ({vt:.0f}°, {vp:.0f}°)")  # fmt: skip
        nl, nv = out["nearest_light"], out["nearest_view"]
        self.captions["nearest"].setText(
            f"Nearest measured: {out['nearest_view_id']}, ω_i ({nl[0]:.0f}°, {nl[1]:.0f}°), "
            f"ω_v ({nv[0]:.0f}°, {nv[1]:.0f}°)"
        )
        self.slices_ready.emit(out)

    def _show_renders(self, out: dict) -> None:
        self.sphere.set_image(out["sphere"], keep_view=True)
        self.cloth.set_image(out["cloth"], keep_view=True)
        if self.model is not None:
            k, f = self.model.key, self.model.fill
            self.render_label.setText(
                f"Key light ({k[0]:.0f}°, {k[1]:.0f}°), fill ({f[0]:.0f}°, {f[1]:.0f}°) around "
                "the camera axis; nearest sampled slice per pixel."
            )
        self.renders_ready.emit(out)

    def work(self, fn, *args, on_result=None, busy: str = "", on_finished=None, **kw):
        from app.gui.workers import run_worker

        if busy:
            self.info(busy)
        return run_worker(
            fn, *args, on_result=on_result, on_error=self.error, on_finished=on_finished, **kw
        )
