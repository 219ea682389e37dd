"""Seed and configuration sweeps of in-process simulations (``cduuf sweep``): the grid
(:mod:`.grid`), one run reduced to its row (:mod:`.run`), where runs execute (:mod:`.engines`:
in-process, local processes, Dask), the tables (:mod:`.table`), the figures (:mod:`.figures`) and
the output folder with its resume rule (:mod:`.store`)."""
