"""MPCu Lab's web layer (FastAPI server, viser scene, rerun streaming): depends on ``mpcu``."""

from __future__ import annotations
