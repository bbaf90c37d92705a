"""Processed datasets: raw files in, one folder of scene files out, that is never stale and never runs code.

:class:`ProcessedDataset` is the base of :class:`~pyg_gorela.datasets.Argoverse2`,
:class:`~pyg_gorela.datasets.CommonRoad` and :class:`~pyg_gorela.datasets.HighwaySim` (and of any dataset
that turns raw *items* -- a file, a folder, a generated map -- into scenes). A subclass says what its items
are, which files each is made from, how to build an item's scenes and which settings they depend on; the
base does the rest, the same way for every dataset:

* the processed folder is named by a hash of every setting the scenes depend on (``<split>_<hash>``), so
  other settings never serve old scenes; ``settings.json`` in it says what they were;
* every processed item is recorded with the fingerprint of its raw files (``records.jsonl``); opening the
  dataset checks them: a changed item is processed again, a removed one dropped (:attr:`redone`,
  :attr:`dropped`, one warning each);
* an item that cannot be built is skipped and reported (``report.json``, :class:`SkipReport`) without
  costing the others, and retried once its files change;
* jobs run in worker processes (:func:`run_jobs`); a failure of the machinery is never taken for bad data;
* scenes are stored as plain dicts of tensors and read back with ``weights_only=True``
  (:func:`save_scenes`, :func:`load_scenes`): a processed file cannot run code.

The pieces are public for datasets outside this package: :func:`run_jobs` runs ``function(args)`` for every
job, in ``num_workers`` spawned processes or in the calling process, and yields ``(key, result, error)``
as jobs finish; ``error`` is the exception the *function* raised for that job (the item's own fault: skip
and report it). Everything else -- a worker killed (out of memory, ``os.kill``), a pool that cannot start,
an unpicklable job -- raises :class:`ProcessingError`, and ``KeyboardInterrupt`` propagates. A script that
builds a dataset at its top level without an ``if __name__ == "__main__":`` guard (which spawned workers
would re-run) is detected and processed in the calling process, with a one-line warning.
:func:`fingerprint` describes files by name, size, modification time and (optionally) content hash.
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import hashlib
import inspect
import json
import logging
import math
import multiprocessing
import os
import os.path as osp
import pickle
import re
import sys
from collections import OrderedDict
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import closing
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch_geometric.data import Data, Dataset, HeteroData

from pyg_gorela.serialization import UnsafeFileError, safe_load

log = logging.getLogger(__name__)

#: A fingerprint: ``[[name, size in bytes, modification time in ns(, sha256 of the content)], ...]``, sorted
#: by name (JSON-friendly).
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
def _sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def fingerprint(paths: Union[str, Iterable[str]], content: bool = False) -> Fingerprint:
    """Names, sizes and modification times of ``paths``: a folder (its files, not recursive) or a list of
    files; with ``content``, each entry also holds the SHA-256 of the file (``""`` for a folder or a
    missing file). A missing file or folder gives the entry ``[name, -1, -1]`` / an empty list, so adding
    it later changes the fingerprint. Symbolic links are followed."""
    if isinstance(paths, str):
        if not osp.isdir(paths):
            return []
        paths = [osp.join(paths, name) for name in os.listdir(paths)]
    out: Fingerprint = []
    for path in sorted(paths):
        try:
            st = os.stat(path)
            entry: List[Union[str, int]] = [osp.basename(path), int(st.st_size), int(st.st_mtime_ns)]
        except OSError:
            entry = [osp.basename(path), -1, -1]
        if content:
            entry.append(_sha256(path) if osp.isfile(path) else "")
        out.append(entry)
    return out


def unchanged(recorded: Fingerprint, paths: Union[str, Iterable[str]]) -> Optional[Fingerprint]:
    """Whether the files at ``paths`` are still those ``recorded`` (a :func:`fingerprint`, with or without
    content hashes): the fingerprint to keep if so, :obj:`None` if they changed.

    Names, sizes and modification times that match are taken as unchanged without reading the files. Where
    only modification times differ (a file touched, or the folder copied) and ``recorded`` holds content
    hashes, the files are hashed: equal content is unchanged, and the fingerprint returned carries the new
    times, so that they are not hashed again."""
    now = fingerprint(paths)
    if now == [list(e[:3]) for e in recorded]:
        return recorded
    same_names_and_sizes = [e[:2] for e in now] == [list(e[:2]) for e in recorded]
    if not same_names_and_sizes or any(len(e) < 4 for e in recorded):
        return None
    full = fingerprint(paths, content=True)
    return full if [e[3] for e in full] == [e[3] for e in recorded] else None


class SkipReport:
    """The skipped items of a processed folder, stored as JSON at ``path``:
    ``{"skipped": {key: reason}, "fingerprints": {key: fingerprint}}``.

    An item counts as skipped only while its files still have the fingerprint recorded with it (an entry
    without one is never current). A report that cannot be read is treated as empty (every item is
    retried) with a warning.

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
        self._saved: Optional[Dict[str, Any]] = json.loads(
            json.dumps({"skipped": self._reasons, "fingerprints": self._fingerprints})
        )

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

    def clear(self) -> None:
        """Forget every item (the folder is processed again from scratch)."""
        self._reasons, self._fingerprints = {}, {}

    def save(self) -> None:
        """Write the report atomically (a crash never leaves half a report), unless the file already says
        the same."""
        content = {"skipped": self._reasons, "fingerprints": self._fingerprints}
        if content == self._saved and osp.isfile(self.path):
            return
        os.makedirs(osp.dirname(osp.abspath(self.path)), exist_ok=True)
        tmp = f"{self.path}.tmp{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(content, f, indent=1, sort_keys=True)
        os.replace(tmp, self.path)
        self._saved = json.loads(json.dumps(content))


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


# --- scene files ----------------------------------------------------------------------------------
#: Version of the layout of a processed scene file (:func:`save_scenes`).
SCENE_FILE_VERSION = 1
_SCENE_TYPES = {"HeteroData": HeteroData, "Data": Data}
_PLAIN = (str, int, float, bool, type(None))
#: The key of the dict that stands for a tensor in a stored scene: ``{"__tensor__": i}``.
_TENSOR = "__tensor__"


class ProcessedFileError(ValueError):
    """A processed file that cannot be read: truncated, corrupt, or not a scene file of this version. The
    message names the file and the remedy."""


def _pack(value: Any, where: str, tensors: List[torch.Tensor], index: Dict[int, int]) -> Any:
    """``value`` with each tensor replaced by ``{"__tensor__": i}`` (``tensors[i]``; one ``i`` per tensor
    object, so that tensors shared between scenes are stored once)."""
    if isinstance(value, torch.Tensor):
        if value.layout != torch.strided:
            raise TypeError(f"{where} is a {value.layout} tensor: processed scenes hold dense tensors only")
        if id(value) not in index:
            index[id(value)] = len(tensors)
            tensors.append(value)
        return {_TENSOR: index[id(value)]}
    if isinstance(value, _PLAIN):
        return value
    if isinstance(value, (list, tuple)):
        return type(value)(_pack(v, f"{where}[{i}]", tensors, index) for i, v in enumerate(value))
    if isinstance(value, dict) and _TENSOR not in value:
        return {k: _pack(v, f"{where}[{k!r}]", tensors, index) for k, v in value.items()}
    raise TypeError(
        f"{where} is a {type(value).__module__}.{type(value).__qualname__}: processed scenes hold tensors and "
        f"plain values (str, int, float, bool, None, lists, dicts) only, since they are read with weights_only=True"
    )


def _unpack(value: Any, tensor: Callable[[int], torch.Tensor]) -> Any:
    if isinstance(value, dict):
        if _TENSOR in value:
            return tensor(value[_TENSOR])
        return {k: _unpack(v, tensor) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_unpack(v, tensor) for v in value)
    return value


def save_scenes(path: str, scenes: Sequence[Union[Data, HeteroData]]) -> None:
    r"""Write ``scenes`` to ``path`` atomically (a crash never leaves a half-written file) as plain data that
    :func:`load_scenes` reads with ``weights_only=True``: ``{"version": 1, "buffers": {dtype: tensor},
    "tensors": [[dtype, offset, shape], ...], "scenes": [{"type": "HeteroData", "stores": ...}, ...]}``,
    where ``stores`` is ``data.to_dict()`` with each tensor replaced by ``{"__tensor__": i}``. The tensors
    are packed into one flat buffer per dtype (PyTorch's restricted unpickler costs about as much per
    tensor as a whole scene's data otherwise); a tensor shared between scenes is stored once. The same
    scenes give the same bytes (under the same file name, which names torch's archive).

    Raises:
        TypeError: a scene is not a :class:`~torch_geometric.data.Data` or
            :class:`~torch_geometric.data.HeteroData`, or holds a value other than a dense tensor or a plain
            value (the message names the attribute, e.g. one a ``pre_transform`` set).
    """
    tensors: List[torch.Tensor] = []
    index: Dict[int, int] = {}
    entries = []
    for i, data in enumerate(scenes):
        kind = type(data).__name__
        if _SCENE_TYPES.get(kind) is not type(data):
            raise TypeError(f"scene {i} is a {kind}: processed scenes are Data or HeteroData objects")
        if isinstance(data, HeteroData):
            stores = {}
            for key, store in data.to_dict().items():
                owner = "data" if key == "_global_store" else f"data[{key!r}]"
                stores[key] = {attr: _pack(v, f"{owner}.{attr}", tensors, index) for attr, v in store.items()}
        else:
            stores = {attr: _pack(v, f"data.{attr}", tensors, index) for attr, v in data.to_dict().items()}
        entries.append({"type": kind, "stores": stores})
    groups: Dict[str, List[torch.Tensor]] = {}
    table = []
    for t in tensors:
        name = str(t.dtype).replace("torch.", "")
        group = groups.setdefault(name, [])
        table.append([name, sum(g.numel() for g in group), list(t.shape)])
        group.append(t.detach().cpu().reshape(-1))
    buffers = {name: torch.cat(group) for name, group in groups.items()}
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save({"version": SCENE_FILE_VERSION, "buffers": buffers, "tensors": table, "scenes": entries}, tmp)
    os.replace(tmp, path)


def load_scenes(path: str) -> List[Union[Data, HeteroData]]:
    r"""The scenes :func:`save_scenes` wrote to ``path``, read with ``weights_only=True``: nothing in the
    file can run code. The tensors are views into the file's buffers (one per dtype); tensors shared in the
    file stay shared.

    Raises:
        ~pyg_gorela.serialization.UnsafeFileError: the file holds an object that is not a tensor or plain
            data (it could run code; nothing of it was executed). One line naming the file and the type.
        ProcessedFileError: the file is missing, truncated, corrupt or not a scene file of this version.
    """
    remedy = "pass force_reload=True to process the dataset again"
    try:
        payload = safe_load(path, what="processed scene file")
    except UnsafeFileError:
        raise
    except Exception as e:  # noqa: BLE001 - torch's errors for a missing, truncated or foreign file
        lines = str(e).strip().splitlines()
        raise ProcessedFileError(
            f"cannot read the processed scene file '{path}' ({type(e).__name__}: {lines[0] if lines else ''}): "
            f"it is missing, truncated or corrupt; {remedy}"
        ) from e
    if not isinstance(payload, dict) or payload.get("version") != SCENE_FILE_VERSION:
        raise ProcessedFileError(f"'{path}' is not a processed scene file of version {SCENE_FILE_VERSION}; {remedy}")
    made: Dict[int, torch.Tensor] = {}

    def tensor(i: int) -> torch.Tensor:
        if i not in made:
            dtype, offset, shape = payload["tensors"][i]
            # a view: cloning each tensor would cost more than reading the file
            made[i] = payload["buffers"][dtype][offset : offset + math.prod(shape)].view(shape)
        return made[i]

    try:
        out = []
        for entry in payload["scenes"]:
            out.append(_SCENE_TYPES[entry["type"]].from_dict(_unpack(entry["stores"], tensor)))
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as e:
        raise ProcessedFileError(
            f"'{path}' is not a well-formed processed scene file ({type(e).__name__}: {e}); {remedy}"
        ) from e
    return out


# --- settings -------------------------------------------------------------------------------------
def describe(obj: Any) -> Optional[str]:
    """A description of a callable (``pre_transform``, ``pre_filter``) that is the same in every process:
    the module and qualified name of a function or class (and the line of a lambda), else the ``repr``
    without memory addresses (PyG's transforms print their arguments). :obj:`None` for :obj:`None`."""
    if obj is None:
        return None
    if inspect.isfunction(obj) or inspect.isbuiltin(obj) or inspect.isclass(obj) or inspect.ismethod(obj):
        name = f"{getattr(obj, '__module__', None)}.{getattr(obj, '__qualname__', repr(obj))}"
        # the lambdas of one module share a name: their line tells them apart
        return f"{name}@{obj.__code__.co_firstlineno}" if obj.__name__ == "<lambda>" else name
    return re.sub(r" at 0x[0-9a-fA-F]+", "", repr(obj))


def plain_settings(value: Any) -> Any:
    """``value`` as JSON data: dataclasses as dicts of their fields, tuples as lists, numpy and torch values
    as numbers or lists, anything else (a callable) by :func:`describe`."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain_settings(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): plain_settings(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_settings(v) for v in value]
    if isinstance(value, (np.generic, np.ndarray, torch.Tensor)):
        return value.tolist()
    if isinstance(value, _PLAIN):
        return value
    return describe(value)


def settings_hash(settings: Dict[str, Any]) -> str:
    """Ten hex digits of the SHA-1 of ``settings`` (as :func:`plain_settings`, keys sorted)."""
    text = json.dumps(plain_settings(settings), sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def builder_settings(function: Callable, given: Dict[str, Any], owned: Sequence[str] = ()) -> Dict[str, Any]:
    """The keyword arguments ``function`` runs with when called with ``given``: each of its defaults,
    overridden by ``given`` -- so that a changed default in the code changes the settings too. ``owned``
    are arguments the dataset sets itself (left out).

    Raises:
        TypeError: ``given`` names an argument that ``function`` does not have (or one in ``owned``).
    """
    params = {
        name: p.default
        for name, p in inspect.signature(function).parameters.items()
        if p.default is not inspect.Parameter.empty and name not in owned
    }
    unknown = sorted(set(given) - set(params))
    if unknown:
        raise TypeError(
            f"{function.__name__}() has no argument {', '.join(map(repr, unknown))} to set; it takes "
            f"{', '.join(sorted(params))}"
        )
    return {name: given.get(name, default) for name, default in params.items()}


def scene_graph_settings(lane_kwargs: Dict[str, Any], scene_kwargs: Dict[str, Any]) -> Dict[str, Any]:
    """The arguments of :func:`~pyg_gorela.data.build_lane_graph` and
    :func:`~pyg_gorela.data.build_scene_graph` a dataset builds its scenes with (see
    :func:`builder_settings`), as ``{"lane_graph": ..., "scene_graph": ...}``."""
    from pyg_gorela.data.lane_graph import build_lane_graph
    from pyg_gorela.data.scene_graph import build_scene_graph

    return dict(
        lane_graph=builder_settings(build_lane_graph, lane_kwargs),
        scene_graph=builder_settings(build_scene_graph, scene_kwargs, owned=("scenario_id",)),
    )


def _differences(old: Any, new: Any, prefix: str = "") -> List[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new)):
            out += _differences(old.get(key), new.get(key), f"{prefix}{key}.")
        return out
    return [] if old == new else [f"{prefix[:-1]}: {old!r} -> {new!r}"]


# --- records of the processed items ---------------------------------------------------------------
class _ItemRecords:
    """Key -> record (``fingerprint``, ``files``, ``scenes``, ...) of every processed item of a folder, in
    ``records.jsonl``: one JSON object a line, appended as items finish (a crash or a kill keeps every
    finished item; a torn last line is ignored), a ``{"key": k, "removed": true}`` line for an item that is
    gone, and rewritten without superseded lines by :meth:`save`."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.items: Dict[str, Dict[str, Any]] = {}
        self._lines = 0
        self._dirty = False
        if osp.isfile(path):
            with open(path) as f:
                for line in f:
                    try:
                        record = json.loads(line)
                        key = str(record["key"])
                    except (ValueError, TypeError, KeyError):
                        continue
                    self._lines += 1
                    if record.get("removed"):
                        self.items.pop(key, None)
                    else:
                        self.items[key] = record

    def _append(self, record: Dict[str, Any]) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record, default=str) + "\n")
        self._lines += 1

    def add(self, record: Dict[str, Any]) -> None:
        self.items[record["key"]] = record
        self._append(record)

    def remove(self, key: str) -> None:
        if self.items.pop(key, None) is not None:
            self._append({"key": key, "removed": True})

    def update(self, key: str, **fields: Any) -> None:
        """Change a record in memory only (kept by :meth:`save`; lost on a crash, which costs nothing)."""
        self.items[key].update(fields)
        self._dirty = True

    def clear(self) -> None:
        self.items = {}
        self._dirty = True

    def save(self) -> None:
        if not self._dirty and self._lines == len(self.items):
            return
        tmp = f"{self.path}.tmp{os.getpid()}"
        with open(tmp, "w") as f:
            for record in self.items.values():
                f.write(json.dumps(record, default=str) + "\n")
        os.replace(tmp, self.path)
        self._lines, self._dirty = len(self.items), False


#: ``(function, args)``, then per item of the job ``(key, raw paths, file stem)``, the processed folder,
#: whether an item's scenes go into one file, ``pre_filter`` and ``pre_transform``.
_Job = Tuple[Callable[[Any], Any], Any, List[Tuple[str, Any, str]], str, bool, Optional[Callable], Optional[Callable]]


def _process_job(job: _Job) -> List[Dict[str, Any]]:
    """Worker: fingerprint the job's raw files, build its items' scenes, filter, transform and save them
    (atomically), and return one record per item. The item's own errors raise (reported by
    :func:`run_jobs` as the job's error)."""
    function, args, items, out_dir, one_file, pre_filter, pre_transform = job
    # small tensors: intra-op threads only add overhead (restored for the caller when run in-process)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        # before reading: a file edited while it is processed is seen as changed next time
        prints = [fingerprint(paths, content=True) for _, paths, _ in items]
        built = function(args)
        if len(built) != len(items):
            raise RuntimeError(f"the job built {len(built)} items, not {len(items)}")
        records = []
        for (key, _, stem), fp, (scenes, info) in zip(items, prints, built):
            kept: List[Tuple[int, Any]] = []
            for k, data in enumerate(scenes):
                if pre_filter is not None and not pre_filter(data):
                    continue
                kept.append((k, pre_transform(data) if pre_transform is not None else data))
            if one_file:
                groups = [(f"{stem}.pt", [d for _, d in kept])] if kept else []
            else:
                groups = [(f"{stem}__{k:04d}.pt", [d]) for k, d in kept]
            for name, group in groups:
                save_scenes(osp.join(out_dir, name), group)
            records.append(
                dict(
                    key=key,
                    fingerprint=fp,
                    files=[[name, len(group)] for name, group in groups],
                    scenes=len(kept),
                    rejected_by_pre_filter=len(scenes) - len(kept),
                    **info,
                )
            )
        return records
    finally:
        torch.set_num_threads(threads)


def check_positive(name: str, value: Any) -> float:
    """``value`` as a float, or a :class:`ValueError` naming ``name`` when it is not a finite number > 0."""
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"'{name}' must be a finite number > 0, got {value!r}")
    return float(value)


def raw_entries(folder: str, keep: Callable[[str], bool], what: str, entries: str, hint: str) -> List[str]:
    """The sorted names in ``folder`` that ``keep`` accepts (a dataset's raw items).

    Raises:
        FileNotFoundError: ``folder`` is missing (``"<what>: no folder '<folder>'. <hint>"``) or holds no
            such name (``"<what>: no <entries> in '<folder>'. <hint>"``).
    """
    if not osp.isdir(folder):
        raise FileNotFoundError(f"{what}: no folder '{folder}'. {hint}")
    names = sorted(name for name in os.listdir(folder) if keep(name))
    if not names:
        raise FileNotFoundError(f"{what}: no {entries} in '{folder}'. {hint}")
    return names


# --- the base dataset -----------------------------------------------------------------------------
class ProcessedDataset(Dataset):
    r"""Base of the datasets that process raw *items* (a file, a folder, a generated map) into scenes, one
    or more per item, stored in a processed folder that is keyed by every setting the scenes depend on and
    checked against the raw files each time the dataset is opened.

    A :class:`torch_geometric.data.Dataset`: ``raw_dir`` / ``processed_dir``, ``len`` / ``get``,
    ``transform`` applied on access, ``pre_transform`` / ``pre_filter`` applied while processing,
    ``force_reload``. What the base does on opening (:meth:`process`):

    * **Settings.** The folder is ``processed_root/<split>_<hash>``, the hash of :meth:`processed_settings`
      (the subclass's :meth:`settings`, the processed-format version, ``pre_transform`` and
      ``pre_filter``), which ``settings.json`` holds; with a ``processed_root`` given for a dataset of raw
      files, the hash covers the raw folder's real path too, so that several raw folders (folds, copies)
      share one processed root without dropping each other's scenes. A folder given as ``processed_dir``
      that holds scenes of other settings is processed again, with a warning naming the differences.
    * **Raw files.** Each processed item is recorded in ``records.jsonl`` with the fingerprint of its raw
      files (names, sizes, modification times and content hashes). An item whose files changed is
      processed again (:attr:`redone`); an item no longer among the raw files is dropped with its scenes
      (:attr:`dropped`); a new one is processed. Each gives one warning. A file whose time changed but
      whose content did not (touched, or the folder copied) is not processed again.
    * **Bad items.** An item whose building raises is skipped and listed with the reason in ``report.json``
      (:attr:`skipped`, :class:`SkipReport`), and tried again once its files change; the others are
      processed (unless :attr:`skip_failed` is false: then the error propagates).
    * **Workers.** Jobs run in ``num_workers`` spawned processes (:func:`run_jobs`); a killed worker or
      Ctrl-C raises, keeping every finished item, and the next run resumes.
    * **Safe files.** Scenes are stored as plain data (:func:`save_scenes`) and read with
      ``weights_only=True`` (:func:`load_scenes`): a processed file that could run code is refused
      (:class:`~pyg_gorela.serialization.UnsafeFileError`), a truncated one raises
      :class:`ProcessedFileError`, each naming the file. PyG's own ``pre_transform.pt`` / ``pre_filter.pt``
      (which PyG reads with the full unpickler) are neither written nor read.

    A subclass sets its attributes, then calls ``super().__init__``. It implements :meth:`settings` and
    :meth:`item_job` (or :meth:`jobs`, for jobs of several items); its items are the entries of
    ``root/<split>`` that :meth:`is_raw_item` accepts when it sets :attr:`raw_hint`, else it implements
    :meth:`raw_keys`; it implements :meth:`item_paths` where an item's files are not ``raw_dir/<key>``.

    Args:
        root (str): The dataset's folder.
        split (str): The split (a sub-folder of ``root`` for file datasets).
        transform (callable, optional): As in :class:`torch_geometric.data.Dataset`.
        pre_transform (callable, optional): As in :class:`torch_geometric.data.Dataset`; part of the
            settings (by :func:`describe`), picklable when ``num_workers > 0``.
        pre_filter (callable, optional): As ``pre_transform``; a scene it rejects is not stored (counted in
            the item's record).
        log (bool): Show a progress bar while processing. (default: :obj:`True`)
        force_reload (bool): Process every item again. (default: :obj:`False`)
        processed_root (str, optional): Where the processed folders go. (default: ``root/processed``)
        processed_dir (str, optional): One folder to use instead of ``processed_root/<split>_<hash>``; it is
            processed again whenever the settings differ from those it holds. (default: :obj:`None`)
        num_workers (int, optional): Worker processes; ``0`` processes in this process.
            (default: ``min(8, os.cpu_count())``)
        cache_size (int): Processed files kept in memory by :meth:`get` (for files of many scenes).
            (default: ``0``)
    """

    #: Version of the processed scenes; part of the settings, so that a new version gets a new folder.
    processed_format: int = 3
    #: What the items are called in messages.
    item_name: str = "items"
    #: The progress bar's first word.
    action: str = "Processing"
    #: Whether an item's scenes are stored in one file (sharing tensors, e.g. a map's lane graph) or in one
    #: file each.
    scenes_in_one_file: bool = True
    #: Whether an item whose building raises is skipped and reported (else the error propagates).
    skip_failed: bool = True
    #: For datasets whose items are the entries of ``root/<split>`` that :meth:`is_raw_item` accepts: how to
    #: get them (``{split}`` is replaced), said when there are none. :obj:`None` for items that are not files.
    raw_hint: Optional[str] = None
    #: What such an entry is called in that message.
    raw_entry_name: str = "entries"

    def __init__(
        self,
        root: str,
        split: str,
        transform: Optional[Callable] = None,
        pre_transform: Optional[Callable] = None,
        pre_filter: Optional[Callable] = None,
        log: bool = True,
        force_reload: bool = False,
        processed_root: Optional[str] = None,
        processed_dir: Optional[str] = None,
        num_workers: Optional[int] = None,
        cache_size: int = 0,
    ) -> None:
        name = type(self).__name__
        num_workers = min(8, os.cpu_count() or 1) if num_workers is None else num_workers
        for arg, value in (("num_workers", num_workers), ("cache_size", cache_size)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise TypeError(f"{name}: '{arg}' must be an integer >= 0, got {value!r}")
            if value < 0:
                raise ValueError(f"{name}: '{arg}' must be >= 0, got {value}")
        self.split = split
        self.num_workers = int(num_workers)
        self.cache_size = int(cache_size)
        root = osp.expanduser(root)
        # A processed root given apart from the dataset's may serve several raw folders of one split and
        # settings (folds, copies): their folders are then told apart by the raw folder too, so that one
        # never drops the other's scenes as gone from its raw files.
        self._raw_folder_in_key = processed_root is not None and self.raw_hint is not None
        self.processed_root = osp.join(root, "processed") if processed_root is None else osp.expanduser(processed_root)
        self._given_processed_dir = None if processed_dir is None else osp.expanduser(processed_dir)
        #: Keys of the items processed again on opening because their raw files changed.
        self.redone: List[str] = []
        #: Keys of the items dropped on opening because their raw files are gone.
        self.dropped: List[str] = []
        self._records: Dict[str, Dict[str, Any]] = {}
        self._skipped: Dict[str, str] = {}
        self._index: List[Tuple[str, int]] = []
        self._cache: "OrderedDict[str, List[Any]]" = OrderedDict()
        self._folder: Optional[str] = None
        self._raw_items: List[str] = []
        if self.raw_hint is not None:
            folder = osp.join(root, split)
            self._raw_items = raw_entries(
                folder,
                lambda entry: self.is_raw_item(folder, entry),
                name,
                self.raw_entry_name,
                self.raw_hint.format(split=split),
            )
        super().__init__(root, transform, pre_transform, pre_filter, log=log, force_reload=force_reload)

    # ---------------------------------------------------------------------------- what subclasses say
    def settings(self) -> Dict[str, Any]:
        """Everything the scenes depend on besides ``pre_transform`` and ``pre_filter`` (JSON-able, or
        dataclasses)."""
        raise NotImplementedError

    def raw_keys(self) -> List[str]:
        """The items, in index order. (default: the entries of ``root/<split>`` that :meth:`is_raw_item`
        accepts, sorted by name)"""
        if self.raw_hint is None:
            raise NotImplementedError(f"{type(self).__name__} sets no raw_hint: it must say its items")
        return self._raw_items

    def is_raw_item(self, folder: str, entry: str) -> bool:
        """Whether ``entry`` of the raw ``folder`` is an item (with :attr:`raw_hint`). (default: all)"""
        return True

    def item_paths(self, key: str) -> Union[str, List[str]]:
        """The raw files item ``key`` is made from: a list of files, or a folder (its files). (default:
        ``[raw_dir/key]``)"""
        return [osp.join(self.raw_dir, key)]

    def file_stem(self, key: str) -> str:
        """The processed files of ``key`` are ``<stem>.pt`` or ``<stem>__<k>.pt``. (default: ``key``)"""
        return key

    def item_job(self, key: str) -> Tuple[Callable[[Any], Any], Any]:
        """``(function, args)`` building item ``key``: a module-level function (picklable) whose
        ``function(args)`` returns ``[(scenes, info)]``, ``info`` a JSON-able dict kept in the item's
        record (its keys other than ``key``, ``fingerprint``, ``files``, ``scenes`` and
        ``rejected_by_pre_filter``)."""
        raise NotImplementedError

    def jobs(self, keys: List[str]) -> List[Tuple[Callable[[Any], Any], Any, List[str]]]:
        """``(function, args, keys)`` of each job for ``keys``: ``function(args)`` returns one
        ``(scenes, info)`` per key, in order. (default: one job per item, by :meth:`item_job`)"""
        return [(*self.item_job(key), [key]) for key in keys]

    # ---------------------------------------------------------------------------- PyG's interface
    def processed_settings(self) -> Dict[str, Any]:
        """What the processed folder is keyed by: :meth:`settings`, the dataset, the split, the processed
        format, ``pre_transform`` and ``pre_filter`` (as JSON data)."""
        return plain_settings(
            dict(
                dataset=type(self).__name__,
                format=self.processed_format,
                split=self.split,
                settings=self.settings(),
                pre_transform=describe(self.pre_transform),
                pre_filter=describe(self.pre_filter),
            )
        )

    @property
    def raw_dir(self) -> str:
        return osp.join(self.root, self.split)

    @property
    def raw_file_names(self) -> List[str]:
        return self.raw_keys()

    @property
    def processed_dir(self) -> str:
        if self._given_processed_dir is not None:
            return self._given_processed_dir
        if self._folder is None:
            key = self.processed_settings()
            if self._raw_folder_in_key:
                key = {**key, "raw_folder": osp.realpath(self.raw_dir)}
            self._folder = osp.join(self.processed_root, f"{self.split}_{settings_hash(key)}")
        return self._folder

    @property
    def processed_file_names(self) -> List[str]:
        return [name for record in self._records.values() for name, _ in record["files"]]

    @property
    def records(self) -> Dict[str, Dict[str, Any]]:
        """Key -> record of each processed item, in index order: ``scenes`` (how many it gave),
        ``rejected_by_pre_filter``, ``files``, ``fingerprint`` and what the dataset adds."""
        return {key: dict(record) for key, record in self._records.items()}

    @property
    def skipped(self) -> Dict[str, str]:
        """Key -> reason of each item that could not be processed and whose files have not changed since."""
        return dict(self._skipped)

    def _process(self) -> None:
        # PyG's version unpickles `pre_transform.pt` with the full unpickler: never call it
        self.process()

    def process(self) -> None:
        """Bring the processed folder up to date with the settings and the raw files (see the class)."""
        name = type(self).__name__
        os.makedirs(self.processed_dir, exist_ok=True)
        records = _ItemRecords(osp.join(self.processed_dir, "records.jsonl"))
        report = SkipReport(osp.join(self.processed_dir, "report.json"))
        self._check_settings(records, report)
        keys = self.raw_keys()
        present = set(keys)
        self.dropped = sorted(k for k in records.items if k not in present)
        for key in self.dropped:
            self._remove_files(records.items[key]["files"])
            records.remove(key)
        for key in report.skipped:
            if key not in present:
                report.discard(key)
        todo, self.redone, lost = [], [], []
        for key in keys:
            record = records.items.get(key)
            if record is not None:
                now = unchanged(record["fingerprint"], self.item_paths(key))
                if now is None:
                    self.redone.append(key)
                    todo.append(key)
                elif not all(osp.isfile(osp.join(self.processed_dir, file)) for file, _ in record["files"]):
                    lost.append(key)  # a processed file deleted by hand: made again
                    todo.append(key)
                elif now is not record["fingerprint"]:
                    records.update(key, fingerprint=now)
            elif not report.is_skipped(key, lambda: fingerprint(self.item_paths(key))):
                todo.append(key)
        try:
            self._run(todo, records, report)
        finally:  # also after a crash or an interrupt: what finished is kept, nothing else is recorded
            records.save()
            report.save()
        what = f"{len(keys)} {self.item_name}"
        if self.redone:
            log.warning(
                "%s: %d of %s changed since they were processed and were processed again: %s",
                name,
                len(self.redone),
                what,
                ", ".join(self.redone[:5]) + (", ..." if len(self.redone) > 5 else ""),
            )
        if lost:
            log.warning(
                "%s: the processed files of %d %s were missing from '%s' and were made again: %s",
                name,
                len(lost),
                self.item_name,
                self.processed_dir,
                ", ".join(lost[:5]) + (", ..." if len(lost) > 5 else ""),
            )
        if self.dropped:
            log.warning(
                "%s: %d %s processed before are no longer in '%s' and were dropped: %s",
                name,
                len(self.dropped),
                self.item_name,
                self.raw_dir,
                ", ".join(self.dropped[:5]) + (", ..." if len(self.dropped) > 5 else ""),
            )
        self._records = {k: records.items[k] for k in keys if k in records.items}
        self._skipped = {k: r for k, r in report.skipped.items() if k in present and k not in self._records}
        self._index = [(file, j) for record in self._records.values() for file, n in record["files"] for j in range(n)]
        self._cache.clear()

    def _check_settings(self, records: _ItemRecords, report: SkipReport) -> None:
        """Empty the folder when ``force_reload`` is set or it holds scenes of other settings; write
        ``settings.json``."""
        path = osp.join(self.processed_dir, "settings.json")
        wanted = self.processed_settings()
        held: Any = None
        if osp.isfile(path):
            try:
                with open(path) as f:
                    held = json.load(f)
            except (OSError, ValueError):
                held = {"unreadable": path}
        fresh = held is None and not records.items and not report.skipped
        if not self.force_reload and (held == wanted or fresh):
            if held is None:
                self._write_settings(path, wanted)
            return
        if not self.force_reload:
            changes = _differences(held, wanted) if isinstance(held, dict) else ["none recorded"]
            log.warning(
                "%s: '%s' holds scenes made with other settings (%s): processing them again",
                type(self).__name__,
                self.processed_dir,
                "; ".join(changes[:5]) + ("; ..." if len(changes) > 5 else ""),
            )
        for record in records.items.values():
            self._remove_files(record["files"])
        records.clear()
        report.clear()
        self._write_settings(path, wanted)

    @staticmethod
    def _write_settings(path: str, settings: Dict[str, Any]) -> None:
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(settings, f, indent=1, sort_keys=True)
        os.replace(tmp, path)

    def _remove_files(self, files: List[List[Any]], keep: Iterable[str] = ()) -> None:
        keep = set(keep)
        for file, _ in files:
            if file not in keep:
                try:
                    os.remove(osp.join(self.processed_dir, file))
                except FileNotFoundError:
                    pass

    def _run(self, todo: List[str], records: _ItemRecords, report: SkipReport) -> None:
        name = type(self).__name__
        jobs, keys_of = [], {}
        for function, args, keys in self.jobs(todo):
            items = [(k, self.item_paths(k), self.file_stem(k)) for k in keys]
            job = (
                function,
                args,
                items,
                self.processed_dir,
                self.scenes_in_one_file,
                self.pre_filter,
                self.pre_transform,
            )
            jobs.append((keys[0], job))
            keys_of[keys[0]] = keys
        bar = progress(len(todo), f"{self.action} {name} {self.split}", self.log and bool(todo))
        errors: Dict[str, str] = {}
        try:
            with closing(run_jobs(_process_job, jobs, self.num_workers, what=name)) as results:
                for job_key, new_records, error in results:
                    if error is not None and not self.skip_failed:
                        raise error
                    for i, key in enumerate(keys_of[job_key]):
                        old = records.items.get(key)
                        if error is None:
                            record = new_records[i]
                            if old is not None:
                                self._remove_files(old["files"], keep=[f for f, _ in record["files"]])
                            records.add(record)
                            report.discard(key)
                        else:
                            errors[key] = f"{type(error).__name__}: {error}"
                            report.record(key, errors[key], fingerprint(self.item_paths(key)))
                            if old is not None:  # changed into a file that cannot be built: no stale scenes
                                self._remove_files(old["files"])
                                records.remove(key)
                    bar.update(len(keys_of[job_key]))
        finally:
            bar.close()
        log_skipped(log, name, self.item_name, errors, len(todo), report)

    def len(self) -> int:
        return len(self._index)

    def get(self, idx: int) -> Union[Data, HeteroData]:
        file, j = self._index[idx]
        if not self.cache_size:
            return load_scenes(osp.join(self.processed_dir, file))[j]
        scenes = self._cache.get(file)
        if scenes is None:
            scenes = load_scenes(osp.join(self.processed_dir, file))
            self._cache[file] = scenes
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(file)
        # a shallow copy: transforms that set attributes must not change the cached scene
        return copy.copy(scenes[j])

    def __repr__(self) -> str:
        return f"{type(self).__name__}({len(self)}, split={self.split!r})"
