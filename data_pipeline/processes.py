"""Worker processes that end with their parent: `exit_with_parent`, the initializer of every
worker pool the data pipeline starts (the loader's grain mp_prefetch workers, ingest's
`--workers` pool), so a `kill -9` of the main process leaves no orphans behind.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time

__all__ = ["PARENT_POLL_S", "exit_with_parent"]

PARENT_POLL_S = 0.5


def exit_with_parent(worker_index: int = 0, worker_count: int = 1) -> None:
    """Worker initializer (grain's `worker_init_fn` signature; ProcessPoolExecutor calls it
    with no arguments): a daemon thread ends the worker (os._exit) within `PARENT_POLL_S` of
    its parent's death, so a `kill -9` of the main process leaves no orphaned workers holding
    memory and open files, or writing further output.

    It polls `os.getppid()` (an orphan is re-parented, so its parent pid changes) rather than
    using Linux's PR_SET_PDEATHSIG, which fires when the parent *thread* that started the
    worker exits (grain starts workers from pool threads), and works on every POSIX system.
    When the workers are gone, multiprocessing's resource tracker (a child of the same
    parent) reads the end of its pipe and exits too."""
    del worker_index, worker_count
    parent = multiprocessing.parent_process()
    ppid = parent.pid if parent is not None and parent.pid is not None else os.getppid()

    def watch() -> None:
        while os.getppid() == ppid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="tau0-exit-with-parent", daemon=True).start()
