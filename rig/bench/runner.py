"""Running a benchmark's simulated cases: one process each, results logged as they finish.

The grid benchmarks (``accuracy``, ``projection``) share this: the cases go to a process pool (or run in
this process with ``jobs=1``), each result is appended to a JSON-lines log the moment it arrives, so an
interrupted run keeps what it finished, and a progress bar counts them.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, TypeVar

from rig import strict_json

Case = TypeVar("Case")


def run_cases(name: str, cases: Sequence[Case], run: Callable[[Case], dict[str, Any]], jobs: int,
              log_path: str | None = None) -> list[dict[str, Any]]:
    """Every case's result (in the order they finish), each also appended to ``log_path`` if given."""
    from rig.progress import progress_bar

    results: list[dict[str, Any]] = []
    log = open(log_path, "a") if log_path else None
    try:
        with progress_bar(name, len(cases)) as advance:
            def done(result: dict[str, Any]) -> None:
                results.append(result)
                if log is not None:
                    log.write(strict_json.dumps(result) + "\n")
                    log.flush()
                advance()

            if jobs > 1:
                os.environ.setdefault("OMP_NUM_THREADS", "1")
                with ProcessPoolExecutor(max_workers=jobs) as pool:
                    for future in as_completed([pool.submit(run, c) for c in cases]):
                        done(future.result())
            else:
                for case in cases:
                    done(run(case))
    finally:
        if log is not None:
            log.close()
    return results
