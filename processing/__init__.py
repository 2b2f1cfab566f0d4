"""btfcap's numerics and session store: no Qt, no hardware, no faces."""

__version__ = "0.1.0"
