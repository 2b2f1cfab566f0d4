"""Fixtures shared by the whole suite.

Real test data (calibration photos and corner files, with their licences) lives in the repository
under tests/data/ (tests/data/calibration/README.md) and ships in the sdist: no test depends on
files beside the checkout.
"""
