"""``python -m mpcu`` runs the command line."""

from __future__ import annotations

import sys

from mpcu.cli import main

sys.exit(main())
