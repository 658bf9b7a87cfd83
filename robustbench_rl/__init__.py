"""robustbench-rl: offline distributionally robust RL benchmark suite."""

import os as _os

# Before torch loads OpenMP: a waiting OpenMP thread sleeps at once instead of spinning, so that two
# processes sharing the cores do not spin against each other (``robustbench bench --contention``
# measures it). A value the user set is kept; ROBUSTBENCH_OMP_WAIT=default leaves OpenMP's own.
if "OMP_WAIT_POLICY" not in _os.environ and _os.environ.get("ROBUSTBENCH_OMP_WAIT") != "default":
    _os.environ["OMP_WAIT_POLICY"] = "PASSIVE"

__version__ = "0.1.0"
