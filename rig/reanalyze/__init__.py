"""`rig reanalyze`: the pipeline and scoring again over archived trials, as Dask tasks, results versioned.

One job per module:

* :mod:`rig.reanalyze.settings` – the full settings of a result, their canonical JSON and hash,
  ``--sweep`` overrides and their cross product;
* :mod:`rig.reanalyze.task` – one trial under one settings: what a Dask worker runs (no catalog access);
* :mod:`rig.reanalyze.engine` – the cluster (a local one, or an existing scheduler), the tasks, and
  committing each result to the catalog in the main process as it arrives;
* :mod:`rig.reanalyze.cli` – ``rig reanalyze``: which trials, which settings, the progress line;
* :mod:`rig.reanalyze.bench` – ``rig bench reanalyze`` (speed-up of a second worker) and
  ``rig bench roi-weight`` (the RoI-weight sweep on the simulated grid).

docs/reanalysis.md says how to use it, on a laptop and on a SLURM cluster.
"""
