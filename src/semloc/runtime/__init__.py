"""Where and how computation runs: executors (this process, worker processes, Ray), the thread
policy, and numeric precision — all chosen at run time from what this machine can do.

* :mod:`semloc.runtime.units` — executor config, work units, tasks, the :class:`Executor` protocol;
* :mod:`semloc.runtime.executor` — the local and process executors and :func:`build_executor`;
* :mod:`semloc.runtime.ray_executor` — the Ray executor (``pip install 'semloc[ray]'``);
* :mod:`semloc.runtime.threads` — how many threads each worker gets (no oversubscription);
* :mod:`semloc.runtime.precision` — float32 or bf16, from what the CPU computes natively.

Nothing here changes results' identity except precision, which is part of every model's key.
"""
