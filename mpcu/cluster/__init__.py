"""Scale-out on a Ray cluster (optional: ``pip install mpcu-lab[ray]``); every default stays local.

:mod:`mpcu.cluster.ray` connects (and says how to install Ray when it is missing); generation and sweeps build
their Ray tasks on it. Nothing here imports Ray until a ``--ray`` path asks for it.
"""
