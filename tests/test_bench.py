"""Smoke test of ``btfcap bench`` (timings are not asserted: speed is the benchmark's job)."""

import json

import pytest

from app.cli import main


def test_bench_runs_both_implementations_at_64(capsys):
    assert main(["bench", "--size", "64", "--repeat", "1", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["size"] == 64
    for impl in ("ours", "reference"):
        for op in ("analyze", "transfer"):
            assert r[impl][op]["min_s"] > 0
        assert r["memory"][impl]["peak_mb"] >= r["memory"][impl]["baseline_mb"] > 0
    assert set(r["speedup"]) == {"analyze", "transfer"}
    # per channel: the pixels, the high-pass, 4 bands at each of 4 scales, the 4x4 low-pass
    bands = 64 * 64 + 4 * (64**2 + 32**2 + 16**2 + 8**2) + 4 * 4
    assert r["floor"]["n_coefficients"] == 3 * (64 * 64 + bands)


def test_bench_prints_a_table(capsys):
    assert main(["bench", "--size", "32", "--repeat", "1", "--no-memory"]) == 0
    out = capsys.readouterr().out
    assert "speed-up" in out and "analyze" in out and "transfer" in out and "floor" in out


def test_bench_full_reconstructs_a_whole_sampling(capsys):
    args = ["bench", "--full", "--size", "16", "--sampling", "paper13", "--workers", "1"]
    assert main([*args, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["size"] == 16
    assert report["slices"] == 13 * 13


def test_bench_rejects_a_bad_size(capsys):
    assert main(["bench", "--size", "31"]) == 1
    assert "--size" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, said",
    [
        (["--full", "--workers", "0"], "argument --workers: expected an integer within 1..1024"),
        (["--process", "--workers", "-1"], "argument --workers: expected an integer within"),
        (["--full", "--sampling", "bonn8"], "argument --sampling: unknown direction set 'bonn8'"),
    ],
)
def test_bench_rejects_bad_workers_and_samplings_before_it_starts(args, said, capsys):
    with pytest.raises(SystemExit) as info:
        main(["bench", *args])
    assert info.value.code == 2
    assert said in capsys.readouterr().err


def test_bench_process_times_stages_beside_the_caches_off_path(capsys):
    args = ["bench", "--process", "--size", "48", "--shots", "5", "--workers", "1", "--sample", "1"]
    assert main([*args, "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    run = r["run"]
    assert run["shots"] == 5 and run["slices"] > 0
    assert {"lights", "maps", "slices", "statistics"} <= set(run["stages_s"])
    assert abs(sum(run["stages_share"].values()) - 1) < 1e-9
    s = r["sample"]
    assert s["identical_slices"] and s["slices_per_shot"] > 0
    assert set(s["caches_on_s_per_shot"]) == {"lights", "decode", "rectify", "statistics"}
    assert s["total_off_s_per_shot"] > 0


def test_bench_process_refuses_a_session_that_is_not_simulated(tmp_path, capsys):
    assert main(["bench", "--process", "--session", str(tmp_path)]) == 1
    assert "not a simulated session" in capsys.readouterr().err
