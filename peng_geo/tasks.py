"""The one task runner: a list of independent tasks run on local processes or a dask.distributed cluster, results
yielded as they finish, with a progress bar. Used by ``precompute`` (views, edges) and ``refine`` (satellite,
junctions, orthophoto tiles); the scheduler address checks live in :mod:`peng_geo.scheduler`."""
from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Callable, Iterable, Iterator

from peng_geo.scheduler import scheduler_session


def run_tasks(fn: Callable[..., tuple], args: list[tuple], workers: int = 1, scheduler: Any = None,
              progress: bool = True, desc: str = "") -> Iterator[tuple]:
    """Run ``fn(*a)`` for every ``a`` in ``args``, yielding results as they finish (order not kept).

    ``scheduler``: None (``workers`` local processes), "local" or a dask scheduler address (a client is made for
    this call, see :func:`peng_geo.scheduler.connect_scheduler`), or a ``distributed.Client`` already connected
    (reused, not closed)."""
    bar = _bar(len(args), desc, progress)
    try:
        if not args:
            return
        if scheduler is not None:
            yield from _with_bar(_run_dask(fn, args, scheduler, workers), bar)
        elif workers <= 1:
            yield from _with_bar((fn(*a) for a in args), bar)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = [pool.submit(fn, *a) for a in args]
                yield from _with_bar((f.result() for f in as_completed(futures)), bar)
    finally:
        bar.close()


def _run_dask(fn: Callable[..., tuple], args: list[tuple], scheduler: Any, workers: int) -> Iterator[tuple]:
    if isinstance(scheduler, str):
        with scheduler_session(scheduler, workers) as client:
            yield from _run_dask(fn, args, client, workers)
        return
    from distributed import as_completed as dask_completed
    futures = [scheduler.submit(fn, *a, pure=False) for a in args]
    for future in dask_completed(futures, loop=scheduler.loop):
        yield future.result()


def _bar(total: int, desc: str, progress: bool):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, disable=not progress, unit="task", leave=False)


def _with_bar(results: Iterable[tuple], bar) -> Iterator[tuple]:
    for r in results:
        bar.update(1)
        yield r
