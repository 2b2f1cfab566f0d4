"""Crash-test helper: add shots to a session until killed, acknowledging each on stdout.

Usage: ``python tests/helpers/add_shots.py SESSION`` (the repository on PYTHONPATH).
Prints ``ready`` once the session is open,
then, for every shot, ``<id> <k> <sha256>`` (flushed) right after ``Session.add_shot`` returns.
Shot ``k`` has deterministic bytes (so a redelivery is byte-identical) and source id ``src<k>``;
a run starts two shots before the highest ``k`` already stored, so it redelivers some (the store
must dedupe them) and re-sends the shot a previous run may have left unjournalled.
"""

from __future__ import annotations

import hashlib
import random
import re
import sys

from processing.store.session import Session


def payload(k: int) -> bytes:
    """Shot k's bytes: 1 kB to 400 kB, deterministic in k."""
    rng = random.Random(k)
    return rng.randbytes(rng.randint(1_000, 400_000))


def main(argv: list[str]) -> int:
    session = Session.open(argv[1])
    done = [
        int(m.group(1))
        for s in session.shots
        if s.source_id and (m := re.fullmatch(r"src(\d+)", s.source_id))
    ]
    start = max(0, max(done, default=-1) - 1)
    print("ready", flush=True)
    for k in range(start, start + 10_000):
        data = payload(k)
        sha = hashlib.sha256(data).hexdigest()
        shot = session.add_shot(
            data, f"IMG_{k:05d}.JPG", source_id=f"src{k}", meta={"k": k, "sha256": sha}
        )
        if k % 4 == 0:
            session.flag_shot(shot.id, "checked", f"helper pass over shot {k}")
        print(f"{shot.id} {k} {sha}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
