"""Experiments: a TOML config -> sweeps of small tasks -> one results folder.

``experiment`` loads and validates experiment configs (``[experiment]``, ``[sweep]``,
``[calibration]``, ...; docs/config-reference.md); ``run`` maps each study stage over its tasks,
keeps finished tasks for ``--resume`` and writes the results folder atomically; ``executors``
says where tasks run (this process, a process pool, a Dask cluster). Task seeds depend on the
stage and task index only, so results do not depend on the executor. May import the root
modules and ``tofeval.report``; the studies it runs are found by name (``tofeval.studies``).
"""
