"""Dataset processing that loses nothing: jobs run in worker processes (or in this one), a failure of the
machinery is never taken for bad data, and a skipped item is retried once its files change.

Three pieces, used together by the datasets of this package (and meant for any dataset that processes
raw files into one processed file per item):

* :func:`run_jobs` runs ``function(args)`` for every job, in ``num_workers`` spawned processes or in the
  calling process, and yields ``(key, result, error)`` as jobs finish. ``error`` is the exception the
  *function* raised for that job (the item's own fault: skip and report it). Everything else -- a worker
  killed (out of memory, ``os.kill``), a pool that cannot start, an unpicklable job -- raises
  :class:`ProcessingError`, and ``KeyboardInterrupt`` propagates; then the jobs not yet finished are
  simply not yielded, so the caller records nothing about them. A script that builds a dataset at its top
  level without an ``if __name__ == "__main__":`` guard (which spawned workers would re-run) is detected
  and processed in the calling process, with a one-line warning.
* :func:`fingerprint` describes a folder's or some files' names, sizes and modification times.
* :class:`SkipReport` is the ``report.json`` of skipped items with the reason and the fingerprint of each:
  :meth:`SkipReport.is_skipped` is false once an item's files differ from when it was skipped, so it is
  processed again.

Example::

    report = SkipReport(osp.join(processed_dir, "report.json"))
    todo = [(key, args) for key, args in all_jobs if not report.is_skipped(key, fingerprint(raw(key)))]
    try:
        with closing(run_jobs(build_one, todo, num_workers=4, what="MyDataset")) as results:
            for key, result, error in results:
                if error is None:
                    report.discard(key)
                else:
                    report.record(key, f"{type(error).__name__}: {error}", fingerprint(raw(key)))
    finally:
        report.save()  # what finished before an interrupt or a crash is kept
"""

from __future__ import annotations

import ast
import json
import logging
import multiprocessing
import os
import os.path as osp
import pickle
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple, Union

log = logging.getLogger(__name__)

#: A fingerprint: ``[[name, size in bytes, modification time in ns], ...]``, sorted by name (JSON-friendly).
Fingerprint = List[List[Union[str, int]]]

_REMEDY = (
    "run it again to resume (finished items are kept); if it recurs, use fewer workers or "
    "num_workers=0, and create the dataset under `if __name__ == \"__main__\":` in scripts"
)


class ProcessingError(RuntimeError):
    """The processing machinery failed (a worker died, the pool could not start, a job could not be sent
    to a worker). Nothing about the unfinished items was recorded; the message names the cause and the
    remedy."""


# --- progress ------------------------------------------------------------------------------------
class _Counter:
    """Fallback progress report when tqdm (the ``progress`` extra) is not installed."""

    def __init__(self, total: int, desc: str, enabled: bool) -> None:
        self.total, self.desc, self.enabled, self.n = total, desc, enabled, 0
        self.step = max(1, total // 20)

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.enabled and (self.n % self.step == 0 or self.n == self.total):
            print(f"{self.desc}: {self.n}/{self.total}", flush=True)

    def close(self) -> None:
        pass


def progress(total: int, desc: str, enabled: bool):
    """A progress bar (tqdm when installed, else a plain counter) with ``update(n)`` and ``close()``."""
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return _Counter(total, desc, enabled)
    return tqdm(total=total, desc=desc, disable=not enabled)


# --- fingerprints and the skip report -------------------------------------------------------------
def fingerprint(paths: Union[str, Iterable[str]]) -> Fingerprint:
    """Names, sizes and modification times of ``paths``: a folder (its files, not recursive) or a list of
    files. A missing file or folder gives the entry ``[name, -1, -1]`` / an empty list, so adding it
    later changes the fingerprint. Symbolic links are followed."""
    if isinstance(paths, str):
        if not osp.isdir(paths):
            return []
        paths = [osp.join(paths, name) for name in os.listdir(paths)]
    out: Fingerprint = []
    for path in sorted(paths):
        try:
            st = os.stat(path)
            out.append([osp.basename(path), int(st.st_size), int(st.st_mtime_ns)])
        except OSError:
            out.append([osp.basename(path), -1, -1])
    return out


class SkipReport:
    """The skipped items of a processed folder, stored as JSON at ``path``:
    ``{"skipped": {key: reason}, "fingerprints": {key: fingerprint}}``.

    An item counts as skipped only while its files still have the fingerprint recorded with it; an entry
    without a fingerprint (a report of an older version) is never current, so that item is retried. A
    report that cannot be read is treated as empty (every item is retried) with a warning.

    Args:
        path (str): The JSON file (read now if it exists; written by :meth:`save`).
    """

    def __init__(self, path: str) -> None:
        self.path = path
        self._reasons: Dict[str, str] = {}
        self._fingerprints: Dict[str, Fingerprint] = {}
        if osp.isfile(path):
            try:
                with open(path) as f:
                    raw = json.load(f)
                self._reasons = {str(k): str(v) for k, v in dict(raw.get("skipped", {})).items()}
                self._fingerprints = {str(k): v for k, v in dict(raw.get("fingerprints", {})).items()}
            except (OSError, ValueError, TypeError, AttributeError) as e:
                log.warning("could not read the skip report '%s' (%s): every item is processed again", path, e)
                self._reasons, self._fingerprints = {}, {}

    @property
    def skipped(self) -> Dict[str, str]:
        """Key -> reason of every recorded item (current or not)."""
        return dict(self._reasons)

    def is_skipped(self, key: str, current: Union[Fingerprint, Callable[[], Fingerprint]]) -> bool:
        """Whether ``key`` was skipped and its files still match; ``current`` is its fingerprint now, or a
        function computing it (called only for recorded keys)."""
        if key not in self._reasons or key not in self._fingerprints:
            return False
        now = current() if callable(current) else current
        return self._fingerprints[key] == json.loads(json.dumps(now))

    def record(self, key: str, reason: str, current: Fingerprint) -> None:
        """Record ``key`` as skipped for ``reason`` with the fingerprint of its files."""
        self._reasons[key] = reason
        self._fingerprints[key] = current

    def discard(self, key: str) -> None:
        """Forget ``key`` (it was processed)."""
        self._reasons.pop(key, None)
        self._fingerprints.pop(key, None)

    def save(self) -> None:
        """Write the report atomically (a crash never leaves half a report)."""
        os.makedirs(osp.dirname(osp.abspath(self.path)), exist_ok=True)
        tmp = f"{self.path}.tmp{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump({"skipped": self._reasons, "fingerprints": self._fingerprints}, f, indent=1, sort_keys=True)
        os.replace(tmp, self.path)


# --- running jobs ---------------------------------------------------------------------------------
def log_skipped(
    logger: logging.Logger, what: str, items: str, errors: Dict[str, str], total: int, report: SkipReport
) -> None:
    """One warning for the items ``errors`` skipped out of ``total`` (the first five with their reasons; all of
    them are in ``report``), nothing when none was skipped."""
    if errors:
        logger.warning(
            "%s: skipped %d of %d %s (see %s): %s",
            what,
            len(errors),
            total,
            items,
            report.path,
            "; ".join(f"{k}: {v}" for k, v in sorted(errors.items())[:5]),
        )


def _is_main_guard(node: ast.stmt) -> bool:
    """``if __name__ == "__main__":`` (either order of the comparison)."""
    if not isinstance(node, ast.If) or not isinstance(node.test, ast.Compare):
        return False
    t = node.test
    if len(t.ops) != 1 or not isinstance(t.ops[0], ast.Eq):
        return False
    sides = [t.left, t.comparators[0]]
    names = [s.id for s in sides if isinstance(s, ast.Name)]
    consts = [s.value for s in sides if isinstance(s, ast.Constant)]
    return names == ["__name__"] and consts == ["__main__"]


def unguarded_main_line() -> Optional[str]:
    """``"file:line"`` of the top-level statement of the ``__main__`` script that is running now, when it
    is not inside ``if __name__ == "__main__":`` -- a spawned worker process would run that statement
    again while importing the script. :obj:`None` when it is guarded, when this is not called from a
    script's top level (interactive sessions, ``python -c``), or when the script cannot be read."""
    main = sys.modules.get("__main__")
    if getattr(main, "__file__", None) is None:
        return None
    frame = sys._getframe(1)
    while frame is not None and not (
        frame.f_code.co_name == "<module>" and frame.f_globals.get("__name__") == "__main__"
    ):
        frame = frame.f_back
    if frame is None:
        return None
    filename, line = frame.f_code.co_filename, frame.f_lineno
    try:
        with open(filename) as f:
            tree = ast.parse(f.read())
    except (OSError, SyntaxError, ValueError):
        return None
    for node in tree.body:
        if node.lineno <= line <= (node.end_lineno or node.lineno):
            if _is_main_guard(node) and any(s.lineno <= line <= (s.end_lineno or s.lineno) for s in node.body):
                return None
            return f"{filename}:{line}"
    return None


def _in_spawn_bootstrap() -> bool:
    """True while a spawned process imports the parent's ``__main__`` (before it runs any job)."""
    return bool(getattr(multiprocessing.current_process(), "_inheriting", False))


def _call(function: Callable[[Any], Any], args: Any) -> Tuple[Any, Optional[BaseException]]:
    """Run one job; an exception of the job is returned (picklable), not raised. ``KeyboardInterrupt``
    and ``SystemExit`` are not caught."""
    try:
        return function(args), None
    except Exception as e:  # noqa: BLE001 - the item's own failure, reported to the caller
        try:
            pickle.dumps(e)
        except Exception:  # noqa: BLE001 - an exception that cannot cross the process boundary
            e = RuntimeError(f"{type(e).__name__}: {e}")
        return None, e


def _terminate(pool: ProcessPoolExecutor) -> None:
    """Stop a pool at once: cancel what has not started and end the workers (their writes are atomic)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(timeout=5)


def run_jobs(
    function: Callable[[Any], Any],
    jobs: Sequence[Tuple[str, Any]],
    num_workers: int,
    what: str = "processing",
    initializer: Optional[Callable[[], None]] = None,
) -> Iterator[Tuple[str, Any, Optional[BaseException]]]:
    r"""Run ``function(args)`` for every ``(key, args)`` of ``jobs`` and yield ``(key, result, error)`` as
    each finishes (in completion order).

    ``error`` is the exception ``function`` raised for that job (then ``result`` is :obj:`None`): a fault
    of the item. Failures of the machinery raise instead, after the yielded results, so the caller records
    nothing about the unfinished jobs: :class:`ProcessingError` for a worker that died (killed, out of
    memory, failed to start) or a job or result that cannot be pickled; ``KeyboardInterrupt`` (in this
    process or raised in a worker) propagates. Either way the workers are stopped.

    With ``num_workers > 0`` and more than one job, jobs run in that many *spawned* processes (never
    forked: a fork of a process that ran torch ops can deadlock in OpenMP). ``function`` and the ``args``
    must then be picklable (module-level functions). When called from the top level of a script without
    an ``if __name__ == "__main__":`` guard, which every spawned worker would re-run, the jobs run in the
    calling process instead, with a one-line warning. Iterate it inside ``contextlib.closing(...)`` so
    that the workers stop as soon as the caller's loop ends by an exception.

    Args:
        function (callable): Module-level function of one argument.
        jobs (sequence): ``(key, args)`` pairs; keys name the items in messages.
        num_workers (int): Worker processes; ``0`` runs every job in the calling process.
        what (str, optional): The dataset, for messages. (default: ``"processing"``)
        initializer (callable, optional): Run once in each worker process before its first job.

    Raises:
        ProcessingError: the machinery failed (see above); the message names the cause and the remedy.
    """
    jobs = list(jobs)
    if num_workers < 0:
        raise ValueError(f"{what}: 'num_workers' must be >= 0, got {num_workers}")
    if _in_spawn_bootstrap():
        raise ProcessingError(
            f"{what}: processing started inside a worker process that is importing the main script; create "
            f"the dataset under `if __name__ == \"__main__\":` in that script, or pass num_workers=0"
        )
    if num_workers > 0 and len(jobs) > 1:
        where = unguarded_main_line()
        if where is not None:
            log.warning(
                "%s: processing %d items in this process, not in %d workers: the dataset is created "
                "at %s, outside `if __name__ == \"__main__\":`, which worker processes would re-run",
                what,
                len(jobs),
                num_workers,
                where,
            )
            num_workers = 0
    if num_workers == 0 or len(jobs) <= 1:
        for key, args in jobs:
            result, error = _call(function, args)
            yield key, result, error
        return

    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(num_workers, len(jobs)), mp_context=ctx, initializer=initializer)
    finished = 0
    done = False
    try:
        futures = {pool.submit(_call, function, args): key for key, args in jobs}
        for fut in as_completed(futures):
            try:
                result, error = fut.result()
            except BrokenProcessPool as e:
                raise ProcessingError(
                    f"{what}: a worker process died after {finished} of {len(jobs)} items ({e}): it was killed "
                    f"(for example by the out-of-memory killer) or could not start; no item was recorded as "
                    f"bad: {_REMEDY}"
                ) from e
            except Exception as e:  # noqa: BLE001 - e.g. an unpicklable job or result
                raise ProcessingError(
                    f"{what}: item {futures[fut]!r} could not be passed to or from a worker process "
                    f"({type(e).__name__}: {e}); functions and arguments given to the dataset (pre_transform, "
                    f"pre_filter) must be picklable, or pass num_workers=0"
                ) from e
            finished += 1
            yield futures[fut], result, error
        done = True
    finally:
        if done:
            pool.shutdown(wait=True)
        else:
            _terminate(pool)
