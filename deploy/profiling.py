"""How ``exo run`` runs a service's main: as it is, or under cProfile when asked."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any


def run_profiled(name: str, main: Any, cfg: Any) -> int:
    """Run a service's main; with ``EXO_PROFILE_DIR`` set, under cProfile (its main
    thread, CPU time), the statistics written to ``{dir}/{service}.pstats`` at exit
    (docs/performance.md: a deterministic profile of where a loop's time goes)."""
    directory = os.environ.get("EXO_PROFILE_DIR")
    if not directory:
        return main(cfg)
    import cProfile
    import time

    # The thread's CPU clock, not the wall: time spent preempted, or waiting for the
    # GIL or a socket, is not the loop's work.
    profiler = cProfile.Profile(time.thread_time)
    try:
        return profiler.runcall(main, cfg)
    finally:
        Path(directory).mkdir(parents=True, exist_ok=True)
        profiler.dump_stats(str(Path(directory) / f"{name}.pstats"))
