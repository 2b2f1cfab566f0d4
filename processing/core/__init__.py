"""Foundations every stage shares: errors, progress and cancellation, directions and samplings,
colour transfer functions, the version."""
