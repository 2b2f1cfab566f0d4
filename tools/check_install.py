"""Check an installed btfcap: its resources, and that every import it makes is declared.

Run with the Python of the environment under test, from a folder outside the checkout::

    VENV/bin/python tools/check_install.py                 # the wheel, no extras
    VENV/bin/python tools/check_install.py --extra raw     # the wheel with the 'raw' extra

It fails (exit 1, one line per problem) when

- the program is imported from anywhere but the environment's site-packages (a checkout on the
  path would hide a missing file);
- a shipped resource (target layout, firmware sketch) cannot be read through importlib.resources;
- a module of app/, rig/ or processing/ fails to import;
- a third-party module that the code imports anywhere (at the top, inside a function, or by name
  through importlib.import_module) is neither installed nor the module of an extra declared in the
  wheel's metadata (EXTRA_MODULES below, checked against the metadata both ways);
- without an extra, its feature does not say which extra to install; with it, the feature does not
  work (each check below drives the program's own code path).

The same static scan (:func:`third_party_imports`) backs tests/test_packaging.py on the source.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import importlib.metadata as md
import importlib.util
import pkgutil
import sys
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

PACKAGES = ("app", "rig", "processing")
# The modules each extra brings, by the name the code imports them under.
EXTRA_MODULES: dict[str, set[str]] = {
    "gphoto2": {"gphoto2"},
    "raw": {"rawpy"},
    "cluster": {"distributed", "dask"},
    "gpu": {"torch"},
    "lens": {"lensfunpy"},
}
# Imported by name only where a source checkout is on the path (btfcap bench), never installed.
CHECKOUT_ONLY = {"benchmarks"}


def third_party_imports(files: Iterable[Path]) -> dict[str, set[str]]:
    """Top-level module names imported by ``files`` that are not the standard library or ours.

    Returns
    -------
    dict
        ``{module: {"path:line", ...}}`` for every import statement, relative or absolute, at
        any depth of the code, and every ``importlib.import_module("literal")``.
    """
    found: dict[str, set[str]] = {}
    for path in files:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "import_module"
                and node.args
                and isinstance(node.args[0], ast.Constant)
                and isinstance(node.args[0].value, str)
            ):
                names = [node.args[0].value]
            for name in names:
                top = name.split(".")[0]
                if top in sys.stdlib_module_names or top in PACKAGES or top == "__future__":
                    continue
                found.setdefault(top, set()).add(f"{path}:{getattr(node, 'lineno', 0)}")
    return found


def package_files(root: Path) -> list[Path]:
    """Every .py file of the three packages under ``root``."""
    return sorted(p for pkg in PACKAGES for p in (root / pkg).rglob("*.py"))


def declared_extras() -> set[str]:
    """The extras the installed btfcap's metadata declares (``Provides-Extra``)."""
    return set(md.metadata("btfcap").get_all("Provides-Extra") or [])


def _problem(problems: list[str], text: str) -> None:
    problems.append(text)
    print(f"FAIL {text}")


def check_location(problems: list[str]) -> Path:
    import processing

    where = Path(processing.__file__).resolve().parent
    if "site-packages" not in where.parts:
        _problem(problems, f"processing is imported from {where}, not from site-packages")
    return where.parent


def check_resources(problems: list[str]) -> None:
    from processing.core.resources import firmware_files, layout_names, read_layout

    layouts = layout_names()
    if "pyramid13" not in layouts:
        _problem(problems, f"layout pyramid13 not shipped (found {layouts})")
    elif len(read_layout("pyramid13")["boards"]) != 13:
        _problem(problems, "layout pyramid13 does not hold 13 boards")
    files = firmware_files()
    if "WIRING.md" not in files or not any(k.endswith(".ino") for k in files):
        _problem(problems, f"firmware incomplete: {sorted(files)}")
    print(f"ok   resources: layouts {layouts}, firmware {sorted(files)}")


def check_modules(problems: list[str]) -> None:
    count = 0
    for pkg in PACKAGES:
        module = importlib.import_module(pkg)
        for info in pkgutil.walk_packages(module.__path__, prefix=f"{pkg}."):
            if info.name.endswith("__main__"):
                continue
            try:
                importlib.import_module(info.name)
                count += 1
            except Exception as exc:  # any failure to import is what this check reports
                _problem(problems, f"import {info.name}: {type(exc).__name__}: {exc}")
    print(f"ok   {count} modules import")


def check_declared(problems: list[str], site: Path, extras: set[str]) -> None:
    declared = declared_extras()
    if declared - {"dev"} != set(EXTRA_MODULES):
        _problem(problems, f"extras in the metadata {sorted(declared)} != {sorted(EXTRA_MODULES)}")
    optional = {m: e for e, mods in EXTRA_MODULES.items() for m in mods}
    for module, where in sorted(third_party_imports(package_files(site)).items()):
        first = sorted(where)[0]
        if module in CHECKOUT_ONLY:
            continue
        installed = importlib.util.find_spec(module) is not None
        extra = optional.get(module)
        if extra is None and not installed:
            _problem(problems, f"{first}: imports {module!r}, which is not a declared dependency")
        elif extra is not None and extra in extras and not installed:
            _problem(problems, f"{first}: {module!r} missing although extra {extra!r} is installed")
        elif extra is not None and extra not in extras and installed:
            # Installed without being asked for: then a dependency brings it and it needs no extra.
            print(f"note {module!r} (extra {extra!r}) is installed without its extra")
    print("ok   every third-party import is declared")


# ----------------------------------------------------------------------------------- features
def _expect_error(
    problems: list[str], what: str, call: Callable[[], object], needle: str
) -> None:
    try:
        call()
    except Exception as exc:
        if needle in str(exc):
            print(f"ok   {what} without its extra: {exc}")
            return
        _problem(problems, f"{what}: the message does not name {needle!r}: {exc}")
        return
    _problem(problems, f"{what}: ran without its extra")


def _gphoto2_missing() -> None:
    from rig.gphoto2_camera import import_gphoto2

    import_gphoto2()


def _raw_photo(folder: Path) -> Path:
    path = folder / "not_really.nef"
    path.write_bytes(b"not a raw file" * 64)
    return path


def _raw_read(folder: Path) -> None:
    from processing.formats.photos import read_photo

    read_photo(_raw_photo(folder))


def _cluster_missing() -> None:
    from processing.jobs.executors import DaskExecutor

    DaskExecutor("tcp://127.0.0.1:9")


def _gpu_missing() -> None:
    from processing.jobs.gpu import torch_available

    ok, why = torch_available("cpu")
    if not ok:
        raise RuntimeError(why)


_KNOWN_LENS = ("Canon", "Canon EOS 5D Mark II", "Canon EF 50mm f/1.4 USM", 50.0, 2.0)


def _lens_missing() -> None:
    from processing.acquire.lensprofile import LensId, lensfun_vignetting

    lensfun_vignetting(LensId(*_KNOWN_LENS), (60, 40))


def check_extras_missing(problems: list[str], extras: set[str], tmp: Path) -> None:
    """Each extra not installed: its feature says which extra to install."""
    checks = {
        "gphoto2": ("gphoto2://", _gphoto2_missing),
        "raw": ("camera RAW", lambda: _raw_read(tmp)),
        "cluster": ("--scheduler", _cluster_missing),
        "gpu": ("--device cuda", _gpu_missing),
        "lens": ("lensfun profiles", _lens_missing),
    }
    for extra, (what, call) in checks.items():
        if extra not in extras:
            _expect_error(problems, what, call, f"btfcap[{extra}]")


def check_extra_works(problems: list[str], extra: str, tmp: Path) -> None:
    """The feature of ``extra``, through the program's own code path."""
    if extra == "gphoto2":
        from rig.gphoto2_camera import import_gphoto2

        gp = import_gphoto2()
        version = " ".join(gp.gp_library_version(0))
        print(f"ok   gphoto2: libgphoto2 {version}")
    elif extra == "raw":
        from processing.core.errors import InputError
        from processing.formats.photos import read_photo

        try:
            read_photo(_raw_photo(tmp))
        except InputError as exc:
            if "btfcap[raw]" in str(exc):
                _problem(problems, f"raw: rawpy not used: {exc}")
                return
            # LibRaw itself refused the file: the decoder is there and was asked.
            print(f"ok   raw: rawpy decodes (and refuses a fake file: {exc})")
            return
        _problem(problems, "raw: a fake RAW file was decoded")
    elif extra == "cluster":
        import distributed

        from processing.jobs.executors import DaskExecutor

        with distributed.Client(
            processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None
        ) as client:
            ex = DaskExecutor(client)
            total = client.submit(sum, [1, 2, 3]).result(timeout=60)
            if ex.workers < 1 or total != 6:
                _problem(problems, f"cluster: {ex.workers} workers, sum {total}")
                return
        print(f"ok   cluster: Dask {distributed.__version__}, executor on {ex.workers} thread(s)")
    elif extra == "gpu":
        import numpy as np
        import torch

        from processing.jobs.gpu import TorchPyramid, torch_available

        ok, why = torch_available("cpu")
        if not ok:
            _problem(problems, f"gpu: {why}")
            return
        # The steerable pyramid is a tight frame: collapsing the decomposition gives the image
        # back (the CPU pyramid's own round trip, here through the torch transform).
        rng = np.random.default_rng(0)
        image = rng.random((32, 32), dtype=np.float64).astype(np.float32)
        pyr = TorchPyramid((32, 32), torch.device("cpu"))
        x = torch.from_numpy(image)
        back = pyr.collapse(*pyr.decompose(x)).cpu().numpy()
        err = float(np.abs(back - image).max())
        if err > 1e-4:
            _problem(problems, f"gpu: torch pyramid round trip error {err:.2e}")
            return
        print(f"ok   gpu: {why}; torch pyramid round trip max error {err:.1e}")
    elif extra == "lens":
        from processing.acquire.lensprofile import (
            LensId,
            LensProfileUnavailable,
            lensfun_vignetting,
        )

        try:
            v = lensfun_vignetting(LensId(*_KNOWN_LENS), (60, 40))
        except LensProfileUnavailable as exc:
            _problem(problems, f"lens: {exc}")
            return
        # wide open, a fast 50 mm darkens its corners; the centre is the reference
        if not (abs(float(v[20, 30]) - 1) < 1e-2 and float(v[0, 0]) < 0.9):
            _problem(problems, f"lens: implausible profile (centre {v[20, 30]}, corner {v[0, 0]})")
            return
        print(f"ok   lens: lensfun profile of {_KNOWN_LENS[2]}, corner at {float(v[0, 0]):.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--extra", action="append", default=[], choices=sorted(EXTRA_MODULES))
    args = parser.parse_args(argv)
    extras = set(args.extra)
    problems: list[str] = []
    site = check_location(problems)
    check_resources(problems)
    if not extras:  # the same modules with an extra added: the base run imported them all
        check_modules(problems)
    check_declared(problems, site, extras)
    with tempfile.TemporaryDirectory() as tmp:
        check_extras_missing(problems, extras, Path(tmp))
        for extra in sorted(extras):
            check_extra_works(problems, extra, Path(tmp))
    if problems:
        print(f"{len(problems)} problem(s)", file=sys.stderr)
        return 1
    print("install check passed" + (f" (extras: {', '.join(sorted(extras))})" if extras else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

