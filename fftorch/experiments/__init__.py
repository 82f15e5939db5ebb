"""Experiments built on the core: run specs, sweeps and their folders, statistics, figures,
``reproduce`` and the ablation studies. The core (mesh, graph, energy, solvers) never imports it."""
