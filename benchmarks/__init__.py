"""Benchmarks of btfcap against reference implementations (run by ``btfcap bench``)."""
