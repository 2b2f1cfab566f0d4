"""Crash safety of the session store, measured: SIGKILL a writer at random moments.

A subprocess (tests/helpers/add_shots.py) opens the session and adds shots, printing each id
only after ``Session.add_shot`` returned.  The test kills it with SIGKILL at a random moment:
in half the trials 0-50 ms after its 1st to 6th acknowledgement, in the other half 20-300 ms
after the process started (so some land inside ``Session.open``'s own recovery).  After each
kill it opens the session and checks that every acknowledged shot is there with the bytes it
was given (SHA-256 recorded by the helper before storing) and that nothing is stored twice,
although every run redelivers the last shots of the previous one.
"""

from __future__ import annotations

import hashlib
import os
import random
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

from processing.store.session import Session

REPO = Path(__file__).resolve().parents[1]
HELPER = REPO / "tests" / "helpers" / "add_shots.py"
TRIALS = 60


def _run_and_kill(root: Path, rng: random.Random, from_start: bool) -> list[tuple[str, int, str]]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, str(HELPER), str(root)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=REPO,
        env=env,
    )
    early: list[bytes] = []
    try:
        if not from_start:
            # Let it acknowledge a few shots first (however loaded the machine is), then kill it
            # a random moment later: anywhere inside the next add_shot or between two.
            assert proc.stdout is not None
            line = proc.stdout.readline()
            assert line == b"ready\n", line + proc.stderr.read()  # type: ignore[union-attr]
            for _ in range(rng.randint(1, 6)):
                early.append(proc.stdout.readline())
        delay = rng.uniform(0.0, 0.05) if not from_start else rng.uniform(0.02, 0.3)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            pass
        proc.send_signal(signal.SIGKILL)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, err.decode()
    acks = []
    for raw in (b"".join(early) + out).decode().splitlines(keepends=True):
        parts = raw.split()
        if raw.endswith("\n") and len(parts) == 3:
            acks.append((parts[0], int(parts[1]), parts[2]))
    return acks


def test_sigkill_never_loses_or_duplicates_an_acknowledged_shot(tmp_path):
    root = tmp_path / "s"
    Session.create(root, camera="sim://").close()
    rng = random.Random(20260101)
    acknowledged: dict[str, tuple[int, str]] = {}
    stats = Counter()
    for trial in range(TRIALS):
        acks = _run_and_kill(root, rng, from_start=trial % 2 == 1)
        for sid, k, sha in acks:
            assert acknowledged.get(sid, (k, sha)) == (k, sha), "an id was reused"
            acknowledged[sid] = (k, sha)
        stats["acknowledged"] += len(acks)
        with Session.open(root) as s:
            rep = s.reconcile_report
            stats["recovered"] += len(rep.recovered)
            stats["torn_tail"] += rep.torn_tail is not None
            stats["removed_temp"] += len(rep.removed_temp)
            assert not rep.missing and not rep.errors and not rep.size_mismatch, rep
            shots = {x.id: x for x in s.shots}
            lost = [sid for sid in acknowledged if sid not in shots]
            assert not lost, f"trial {trial}: acknowledged shots lost: {lost}"
            for sid, (k, sha) in acknowledged.items():
                shot = shots[sid]
                assert shot.meta == {"k": k, "sha256": sha}
                assert hashlib.sha256(shot.path.read_bytes()).hexdigest() == sha, sid
            by_content = Counter(x.sha256 for x in shots.values())
            dup = [h for h, n in by_content.items() if n > 1]
            assert not dup, f"trial {trial}: {len(dup)} shot(s) stored twice"
            files = sorted(p.name for p in s.shots_dir.iterdir())
            assert files == sorted(x.filename for x in shots.values())
            stats["stored"] = len(shots)
    # Half the runs were killed mid-capture after at least one acknowledged shot.
    assert stats["acknowledged"] >= TRIALS // 2, stats
    print(
        f"\ncrash trials={TRIALS} acknowledged={stats['acknowledged']} "
        f"distinct acknowledged={len(acknowledged)} stored={stats['stored']} lost=0 duplicated=0 "
        f"recovered={stats['recovered']} torn_tails={stats['torn_tail']} "
        f"temp_removed={stats['removed_temp']}"
    )
