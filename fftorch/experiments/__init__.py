"""Experiments built on the core: run specs, sweeps and their folders, statistics, figures,
``reproduce`` and the ablation studies. The core (mesh, graph, energy, solvers) never imports it.

==============  ===============================================================================
module          job
==============  ===============================================================================
``runs``        run texts ``METHOD[key=value,...]:INIT`` and :class:`~.runs.RunSpec`
``config``      :class:`~.config.SweepConfig`, what a sweep computes, and its identity
``plan``        work units in a fixed order, row keys, what is still pending
``rows``        the ``runs.csv`` format (every column's type and meaning), reading and appending
``fields``      the final fields of a sweep folder (``fields/*.npz``)
``folder``      a sweep folder: ``config.json``, mesh copies, resume state, the final merge
``sweep``       :func:`~.sweep.sweep`, which solves the plan (and re-exports the names above)
``distributed`` the same sweep over ``torchrun`` ranks
``stats``       statistics of rows, bootstrap intervals
``figures``     field grids and histograms (matplotlib figures, no pyplot)
``reproduce``   ``fftorch reproduce``: the study on the shipped models
``study``       ``fftorch study``: the ablations
``errors``      :class:`~.errors.SweepError`, :class:`~.errors.SweepWarning`
==============  ===============================================================================

Import the modules by name, e.g. ``from fftorch.experiments.sweep import SweepConfig, sweep``.
"""
