"""``python -m app`` runs the ``btfcap`` command line."""

import sys

from app.cli import main

sys.exit(main())
