"""btfcap devices: not built yet (see the open issues)."""

from __future__ import annotations

import argparse

from processing.errors import BtfcapError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    pass


def run(args: argparse.Namespace) -> int:
    raise BtfcapError("'btfcap devices' is not built yet")
