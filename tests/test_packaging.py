"""The program as a package: shipped resources, declared imports, one version.

The installed wheel itself is checked by ``make package-test`` (tools/package_test.sh); these
tests hold the same rules on the source tree, where they run in a second.
"""

from __future__ import annotations

import importlib.metadata as md
import json
import re
import tomllib
from pathlib import Path

import pytest

from app.cli import main
from processing.core.errors import InputError
from processing.core.resources import firmware_files, layout_names, read_layout
from tools.check_install import EXTRA_MODULES, package_files, third_party_imports

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]


def _name(requirement: str) -> str:
    """The normalised distribution name of ``"opencv-contrib-python-headless>=4.10,<5"``."""
    name = re.split(r"[\s\[<>=!~;]", requirement.strip(), maxsplit=1)[0]
    return re.sub(r"[-_.]+", "-", name).lower()


def _distributions_of(module: str, mapping: dict[str, list[str]]) -> set[str]:
    """The distributions that install top-level ``module``; compiled modules (OpenEXR's .so)
    are missing from packages_distributions(), so the installed files are searched for them."""
    found = {_name(d) for d in mapping.get(module, [])}
    if not found:
        for dist in md.distributions():
            for f in dist.files or []:
                if len(f.parts) == 1 and f.parts[0].split(".")[0] == module:
                    found.add(_name(dist.metadata["Name"]))
    return found


def test_the_shipped_layout_is_the_papers_target():
    # docs/design.md: 13 boards, one top view, 4 tilted 30 degrees, 8 tilted 60 degrees, whose views
    # are the paper13 set.
    paper13 = {(0, 0), *((30, p) for p in (0, 90, 180, 270))}
    paper13 |= {(60, p) for p in (0, 36, 90, 126, 180, 216, 270, 306)}
    assert "pyramid13" in layout_names()
    layout = read_layout("pyramid13")
    assert {tuple(b["view_deg"]) for b in layout["boards"]} == paper13
    assert len(layout["boards"]) == 13
    assert layout == json.loads((REPO / "resources/layouts/pyramid13.json").read_text())


def test_an_unknown_layout_names_the_file_and_the_shipped_ones():
    with pytest.raises(InputError, match=r"nosuch\.json: no such target layout .*pyramid13"):
        read_layout("nosuch")
    with pytest.raises(InputError, match="not a layout name"):
        read_layout("../layouts/pyramid13")


def test_every_third_party_import_is_a_declared_dependency_or_an_extra():
    # What the code imports (anywhere, by name too) against what pyproject.toml declares: an
    # undeclared import works in the checkout's venv and fails in a user's clean install.
    declared = {_name(r) for r in PYPROJECT["dependencies"]}
    extras = PYPROJECT["optional-dependencies"]
    assert set(extras) - {"dev"} == set(EXTRA_MODULES)
    dists_of = md.packages_distributions()
    imports = third_party_imports(package_files(REPO))
    assert "PIL" in imports and "torch" in imports  # the scan sees function-level imports
    for module, where in sorted(imports.items()):
        if module == "benchmarks":  # btfcap bench: a source-checkout tool, never installed
            continue
        extra = next((e for e, mods in EXTRA_MODULES.items() if module in mods), None)
        if extra is not None:
            # "dask[distributed]" brings the distributed package: a name in brackets counts.
            names = {_name(n) for r in extras[extra] for n in re.findall(r"[\w.-]+", r)}
            assert _distributions_of(module, dists_of) <= names, module
            continue
        dists = _distributions_of(module, dists_of)
        assert dists & declared, f"{sorted(where)[0]}: {module} ({dists}) is not declared"


def test_version_comes_from_the_package_metadata(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"btfcap {PYPROJECT['version']}"


def test_firmware_command_writes_the_shipped_sketch(tmp_path, capsys):
    out = tmp_path / "fw"
    assert main(["firmware", "--out", str(out)]) == 0
    src = REPO / "resources" / "firmware"
    sketch = out / "btfcap_shutter" / "btfcap_shutter.ino"
    assert sketch.read_bytes() == (src / "btfcap_shutter" / "btfcap_shutter.ino").read_bytes()
    assert (out / "WIRING.md").read_bytes() == (src / "WIRING.md").read_bytes()
    assert set(firmware_files()) == {"WIRING.md", "btfcap_shutter/btfcap_shutter.ino"}
    # A file the user changed is kept (exit 1, one line naming it) unless --force is given.
    (out / "WIRING.md").write_text("my notes\n")
    capsys.readouterr()
    assert main(["firmware", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "WIRING.md: exists and differs" in err
    assert (out / "WIRING.md").read_text() == "my notes\n"
    assert main(["firmware", "--out", str(out), "--force"]) == 0
    assert (out / "WIRING.md").read_bytes() == (src / "WIRING.md").read_bytes()
