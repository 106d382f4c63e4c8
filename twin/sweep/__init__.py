"""Parameter sweeps (twin.sweep.spec); the names of `from twin.sweep import ...` live on here."""

from twin.sweep.spec import (BOOKKEEPING, DROPPABLE, EXECUTORS, METRICS_PREFIX, SWEEP_KEYS, Axis, Bound, Condition,
                             Executor, GridAxis, Outcome, Point, ProcessExecutor, RangeAxis, RayExecutor, ResultStore,
                             SerialExecutor, Sweep, SweepError, SweepSummary, Task, Verdict, XFail, check_bounds,
                             check_sweep_dir, flatten_metrics, is_timing_column, load_sweep, make_row,
                             outcome_from_folder, parse_bounds, parse_xfail, point_id, read_table, replicate_seed,
                             run_point, run_sweep, table_columns)
