"""Sweeps: many variants of one scenario, run in batches on dask.distributed, resumable.

The public API of sweeps, re-exported from its modules:

- :mod:`phalanx.config.sweep`: the sweep file's schema (:class:`SweepFile`, :class:`Axis`,
  :class:`SweepOutputs`) and :class:`SweepError`;
- :mod:`~phalanx.studies.sweep.plan`: expanding a sweep into validated runs, shape groups
  and tasks (:func:`load_sweep_file`, :func:`plan_sweep`, :func:`make_tasks`);
- :mod:`~phalanx.studies.sweep.engine`: running it on a dask cluster (:func:`run_sweep`,
  :class:`Progress`, :class:`SweepHooks`);
- :mod:`~phalanx.studies.sweep.store`: the output folder (:func:`load_sweep`,
  :func:`completed_runs`), its lock (:func:`lock_output`) and what ``--resume`` accepts
  (:func:`check_resume`);
- :mod:`~phalanx.studies.sweep.report`: its summary table and plots (:func:`write_report`).

>>> from phalanx.studies.sweep import load_sweep, run_sweep
>>> run_sweep("examples/studies/tiny.toml", "runs/tiny")  # doctest: +SKIP
>>> load_sweep("runs/tiny")  # doctest: +SKIP
"""

from phalanx.config.sweep import (
    MAX_RUNS,
    NONE,
    SPECIAL_AXES,
    Axis,
    SweepError,
    SweepFile,
    SweepOutputs,
)
from phalanx.studies.sweep.engine import (
    DEFAULT_CACHE,
    Progress,
    SweepHooks,
    SweepOutcome,
    check_address,
    probe_scheduler,
    run_sweep,
    run_task,
)
from phalanx.studies.sweep.plan import (
    BATCH_MEMORY_BYTES,
    Plan,
    RunSpec,
    auto_batch_size,
    check_field,
    group_batch_size,
    load_sweep_file,
    make_tasks,
    plan_sweep,
    record_bytes,
    resolved_settings,
    run_id_of,
    scenario_features,
    set_field,
)
from phalanx.studies.sweep.report import summary_table, write_report
from phalanx.studies.sweep.store import (
    FORMAT_VERSION,
    LOCK_NAME,
    STRING_COLUMNS,
    OutputLock,
    atomic_write,
    check_resume,
    completed_runs,
    load_sweep,
    lock_output,
    prepare_output,
    read_manifest,
    write_part,
)

__all__ = [
    "BATCH_MEMORY_BYTES",
    "DEFAULT_CACHE",
    "FORMAT_VERSION",
    "LOCK_NAME",
    "MAX_RUNS",
    "NONE",
    "SPECIAL_AXES",
    "STRING_COLUMNS",
    "Axis",
    "OutputLock",
    "Plan",
    "Progress",
    "RunSpec",
    "SweepError",
    "SweepFile",
    "SweepHooks",
    "SweepOutcome",
    "SweepOutputs",
    "atomic_write",
    "auto_batch_size",
    "check_address",
    "check_field",
    "check_resume",
    "completed_runs",
    "group_batch_size",
    "load_sweep",
    "load_sweep_file",
    "lock_output",
    "make_tasks",
    "plan_sweep",
    "prepare_output",
    "probe_scheduler",
    "read_manifest",
    "record_bytes",
    "resolved_settings",
    "run_id_of",
    "run_sweep",
    "run_task",
    "scenario_features",
    "set_field",
    "summary_table",
    "write_part",
    "write_report",
]
