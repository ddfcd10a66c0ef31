"""Curiosity-driven data collection in closed loop (``mpcu explore``): strategies, the loop, its run directory.

:mod:`mpcu.explore.loop` runs rounds of choose -> simulate -> retrain -> score; :mod:`mpcu.explore.strategies`
holds the strategies compared (random, MPCu, Haber et al.'s sampling, ensemble disagreement, and this lab's
designs); :mod:`mpcu.explore.store` makes a run resumable. ``mpcu bench --section explore`` compares them.
"""
