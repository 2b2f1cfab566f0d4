"""The library surface: the names docs/design.md fixes; docs/library.md's walkthrough runs."""

from __future__ import annotations

import re
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import processing

ROOT = Path(__file__).resolve().parents[1]

# docs/design.md, "Library surface": checked from outside the project
CONTRACT = [
    "SteerablePyramid", "analyze", "blend", "transfer", "SliceStats", "Session",
    "light_direction_from_sphere", "calibrate", "process", "reconstruct", "export",
]  # fmt: skip


def test_the_contract_names_are_exported_and_resolve():
    assert set(CONTRACT) <= set(processing.__all__)
    for name in processing.__all__:
        assert getattr(processing, name) is not None, name
    assert callable(processing.SteerablePyramid((16, 16)).decompose)
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        processing.nonsense  # noqa: B018


def test_import_processing_loads_no_wing():
    code = (
        "import processing, sys; "
        "print(sorted(m for m in sys.modules if m.startswith('processing.')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    ).stdout
    assert out.strip() == "['processing.core', 'processing.core.version']"


def test_analyze_transfer_and_blend_agree_with_their_closed_forms():
    rng = np.random.default_rng(3)
    a = rng.random((32, 32, 3), dtype=np.float32)
    sa = processing.analyze(a)
    np.testing.assert_allclose(sa.mean_rgb, a.reshape(-1, 3).mean(0), rtol=1e-5)
    # blending a slice's statistics with itself changes nothing
    same = processing.blend([sa, sa], [0.25, 0.75])
    np.testing.assert_allclose(same.pixel, sa.pixel, rtol=1e-6, atol=1e-7)
    # transfer onto any base gives a texture with the target's pixel histogram
    out = processing.transfer(rng.random((32, 32, 3), dtype=np.float32), sa)
    for c in range(3):
        np.testing.assert_allclose(np.sort(out[..., c].ravel()), np.sort(a[..., c].ravel()),
                                   atol=0.02)  # fmt: skip


@pytest.mark.slow
def test_the_walkthrough_in_docs_library_runs(tmp_path, monkeypatch, capsys):
    text = (ROOT / "docs" / "library.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 1
    monkeypatch.chdir(tmp_path)
    script = tmp_path / "walkthrough.py"
    script.write_text(blocks[0])
    runpy.run_path(str(script), run_name="__main__")
    said = capsys.readouterr().out
    assert "14 shots" in said and "169 slices of 32 px" in said
    assert (tmp_path / "walkthrough" / "knit.btfstats.npz").is_file()
    with processing.open_btf(tmp_path / "walkthrough" / "session" / "derived" / "btf") as r:
        assert len(r.pairs) == 169 and r.meta["complete"] is True
