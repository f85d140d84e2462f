"""Batch identification: every recording reduced by the CLI's own function, on a swappable executor.

One pure function per recording, :func:`identify_text` (``identify_recording`` +
``result_to_dict``, serialized exactly as ``kneerig identify --out`` writes it), run by
``serial``, ``processes`` (``concurrent.futures.ProcessPoolExecutor``, forkserver/spawn context)
or ``dask`` (``distributed``: an existing scheduler, or a ``LocalCluster`` on 127.0.0.1 with the
dashboard off). Workers only compute; the calling process writes every file, one
:class:`~kneerig.outputs.OutputTransaction` per result, as results arrive (Ctrl-C keeps the
finished ones).

Outputs in ``DIR``: ``<stem>.json`` (the ``identify --json`` document), ``<stem>.error`` (one
line) for a recording that failed (removed when it later succeeds), and the sidecar
``.cache.json``: ``{"format", "recordings": {stem: {"key", "input", "input_sha256",
"result_sha256", "session"}}}``. ``key`` is the SHA-256 of the input's SHA-256, its path (the
document records it), the options, the contents of ``--calibration``/``--geometry`` and the
kneerig version; a result whose key is unchanged and whose file still has ``result_sha256`` is
not recomputed. With ``--scheduler`` the cluster's workers (and scheduler) need the same
kneerig installed and the recordings at the same paths. ``session`` (specimen, side, flexion, condition, series, date, operator: the
catalog's columns) is what ``kneerig study`` groups by.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kneerig.errors import BadInputError, KneerigError

EXECUTORS = ("serial", "processes", "dask")
CACHE_NAME = ".cache.json"
CACHE_FORMAT = "kneerig.batch_cache.v1"
SESSION_KEYS = ("specimen_id", "knee_side", "flexion_deg", "condition", "series", "date", "operator")
_CACHE_SAVE_INTERVAL_S = 2.0
MAX_WORKERS_PER_CPU = 4
"""``--workers`` for a pool or cluster kneerig starts itself: at most this many per CPU available
(more processes only compete for the CPUs; 100,000 would start that many processes)."""
# The LocalCluster kneerig starts itself (an existing --scheduler's workers keep their own
# configuration; bench/bench_batch.py measures the effect):
# - its Nannies start workers with MALLOC_TRIM_THRESHOLD_=65536; setting it at all turns off
#   glibc's dynamic mmap threshold, so every large array is mmapped and faulted in afresh (more
#   CPU per recording, in a process pool with the variable set too): this configuration leaves
#   it unset and keeps the single-thread BLAS settings;
# - the event loop's statistical profiler (a stack sample every 10 ms) and its 20 ms tick take
#   the GIL from the reduction's thread that many times a second: off / slowed.
LOCAL_CLUSTER_CONFIG = {
    "distributed.nanny.pre-spawn-environ": {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1,
                                            "OPENBLAS_NUM_THREADS": 1},
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "500ms",
    "distributed.worker.memory.monitor-interval": "500ms",
}


# --------------------------------------------------------------------------------------------
# the pure function (runs in the workers)
# --------------------------------------------------------------------------------------------
def identify_text(path: str, options: Any) -> str:
    """The result document of ``kneerig identify --out`` for ``path``, as text."""
    from reduction.identify import identify_recording, result_to_dict

    doc = result_to_dict(identify_recording(path, options=options))
    return json.dumps(doc, indent=1) + "\n"


def run_one(path: str, options: Any) -> tuple[str, str | None, str | None]:
    """``(path, text, None)`` or ``(path, None, one-line error)``; never raises an Exception."""
    try:
        return path, identify_text(path, options), None
    except KneerigError as error:
        return path, None, str(error)
    except Exception as error:  # noqa: BLE001 - one failed recording must not stop the batch
        return path, None, " ".join(f"{type(error).__name__}: {error}".split())


# --------------------------------------------------------------------------------------------
# inputs, cache
# --------------------------------------------------------------------------------------------
def resolve_inputs(items: Iterable[str]) -> list[str]:
    """Recording paths from catalogs (``.parquet``/``.csv`` with a ``path`` column), directories
    (every ``*.mcap`` below) and files, in order, without duplicates."""
    from recordings.catalog import find_recordings

    paths: list[str] = []
    for item in items:
        if item.endswith((".parquet", ".csv")) and os.path.isfile(item):
            import pandas as pd

            try:
                frame = pd.read_parquet(item) if item.endswith(".parquet") else pd.read_csv(item)
            except Exception as error:  # noqa: BLE001 - pyarrow/pandas raise many kinds
                raise BadInputError(f"catalog {item}: cannot be read ({error})") from None
            if "path" not in frame.columns:
                raise BadInputError(f"catalog {item} has no 'path' column")
            paths += [str(p) for p in frame["path"].dropna()]
        else:
            paths += find_recordings([item])
    seen: set[str] = set()
    return [p for p in paths if not (p in seen or seen.add(p))]


def _file_sha(path: str | None) -> str | None:
    if path is None:
        return None
    from kneerig.inputs import sha256_file

    try:
        return sha256_file(path)
    except (OSError, KneerigError):  # a result file or option file that is gone: no match
        return None


def cache_key(path: str, input_sha256: str, options: Any) -> str:
    """The key of a result: input hash and path, options, option files' contents, version."""
    from kneerig import __version__

    doc = {"input": path, "input_sha256": input_sha256, "options": options.to_dict(),
           "calibration_sha256": _file_sha(options.calibration_file),
           "geometry_sha256": _file_sha(options.geometry_file), "kneerig": __version__}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _key_of_result(path: str, text: str, options: Any) -> tuple[str, str]:
    """(cache key, input SHA-256) of a computed result: the hash identify recorded in the
    document's provenance (taken of the bytes it reduced), else the file's own."""
    try:
        sha = json.loads(text)["provenance"]["input_sha256"]
    except (ValueError, KeyError, TypeError):
        sha = None
    if not (isinstance(sha, str) and len(sha) == 64):
        from kneerig.inputs import sha256_file

        sha = sha256_file(path)
    return cache_key(path, sha, options), sha


def load_cache(out_dir: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """The sidecar's ``recordings`` map (empty if missing or unreadable: then all recompute)."""
    try:
        with open(Path(out_dir) / CACHE_NAME, encoding="utf-8") as fh:
            doc = json.load(fh)
    except (OSError, ValueError):
        return {}
    recs = doc.get("recordings") if isinstance(doc, dict) else None
    return {k: v for k, v in recs.items() if isinstance(v, dict)} if isinstance(recs, dict) else {}


def _save_cache(out_dir: str, cache: dict[str, dict[str, Any]]) -> None:
    from kneerig.outputs import OutputTransaction

    text = json.dumps({"format": CACHE_FORMAT, "recordings": dict(sorted(cache.items()))},
                      indent=1) + "\n"
    with OutputTransaction(force=True) as tx:
        tx.write_text("cache", os.path.join(out_dir, CACHE_NAME), text)


def _text_sha(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# --------------------------------------------------------------------------------------------
# executors: each yields run_one's tuples as they complete
# --------------------------------------------------------------------------------------------
def _warm() -> int:
    """Run once in each worker before the first recording: the imports a reduction needs (what a
    fresh interpreter spends its first second on), paid while the caller still hashes inputs."""
    import reduction.identify  # noqa: F401
    import recordings.reader  # noqa: F401

    return os.getpid()


class _Executor:
    """``serial``: runs in the calling process. Subclasses start their workers in :meth:`start`
    (called in a background thread, so that start-up overlaps the input hashing) and
    :meth:`close` them."""

    def __init__(self, workers: int, scheduler: str | None) -> None:
        self.workers, self.scheduler = workers, scheduler

    def start(self) -> None:
        pass

    def run(self, paths: list[str], options: Any) -> Iterator[tuple]:
        for p in paths:
            yield run_one(p, options)

    def close(self) -> None:
        pass


class _Processes(_Executor):
    def start(self) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, wait

        method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
        self.pool = ProcessPoolExecutor(max_workers=self.workers,
                                        mp_context=multiprocessing.get_context(method))
        wait([self.pool.submit(_warm) for _ in range(self.workers)])

    def run(self, paths: list[str], options: Any) -> Iterator[tuple]:
        from concurrent.futures import as_completed

        futures = {self.pool.submit(run_one, p, options): p for p in paths}
        for fut in as_completed(futures):
            yield _outcome(fut, futures[fut], "worker process")

    def close(self) -> None:
        pool = getattr(self, "pool", None)
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


class _Dask(_Executor):
    client: Any = None
    cluster: Any = None

    def start(self) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise BadInputError("--executor dask needs the optional 'distributed' package "
                                "(pip install 'kneerig[cluster]')") from None
        import logging

        if self.scheduler:
            try:
                self.client = Client(self.scheduler, timeout="10s")
            except OSError as error:
                raise BadInputError(f"--scheduler {self.scheduler}: cannot connect ({error})") from None
            return
        import dask

        from kneerig.viz import SERVE_BIND_IP

        with dask.config.set(LOCAL_CLUSTER_CONFIG):  # the Nannies hand it to their workers
            # no dashboard; the scheduler's HTTP server (its health, metrics and info routes,
            # started even then) on a free port: by default it takes 8787, and with another
            # cluster's dashboard there it printed a 4-line "Port 8787 is already in use" warning
            self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                        host=SERVE_BIND_IP, dashboard_address=None, processes=True,
                                        scheduler_kwargs={"dashboard_address": f"{SERVE_BIND_IP}:0"},
                                        silence_logs=logging.ERROR)
        self.client = Client(self.cluster)
        self.client.run(_warm)

    def run(self, paths: list[str], options: Any) -> Iterator[tuple]:
        from distributed import as_completed

        futures = {self.client.submit(run_one, p, options, pure=False): p for p in paths}
        for fut in as_completed(futures):
            yield _outcome(fut, futures[fut], "dask")

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _outcome(fut: Any, path: str, where: str) -> tuple[str, str | None, str | None]:
    """run_one's tuple, or the executor's own failure (a crashed worker, a cluster whose
    environment lacks kneerig) as that recording's one-line error."""
    try:
        return fut.result()
    except Exception as error:  # noqa: BLE001 - KeyboardInterrupt (Ctrl-C) propagates
        return path, None, " ".join(f"{where}: {type(error).__name__}: {error}".split())


_EXECUTORS: dict[str, type[_Executor]] = {"serial": _Executor, "processes": _Processes, "dask": _Dask}


# --------------------------------------------------------------------------------------------
@dataclass
class BatchReport:
    """What a batch did; ``results`` holds one entry per recording, in input order."""

    computed: int = 0
    cached: int = 0
    failed: int = 0
    results: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"computed": self.computed, "cached": self.cached, "failed": self.failed,
                "results": self.results}


def _session_of(path: str) -> dict[str, Any]:
    from recordings.catalog import catalog_recording

    row = catalog_recording(path, sha256=False)
    return {k: row.get(k) for k in SESSION_KEYS}


def batch_identify(inputs: Iterable[str], out_dir: str | os.PathLike[str], *, options: Any,
                   executor: str = "processes", workers: int | None = None,
                   scheduler: str | None = None, progress: bool = True) -> BatchReport:
    """Identify every recording of ``inputs`` into ``out_dir`` (see the module docstring).

    Parameters
    ----------
    inputs
        Catalog files, directories or recordings (:func:`resolve_inputs`).
    out_dir
        Result directory (created if missing).
    options : reduction.identify.IdentifyOptions
        The identification options (the same for every recording).
    executor
        ``serial``, ``processes`` or ``dask`` (``scheduler`` given: that cluster; else a
        ``LocalCluster`` of ``workers`` processes on 127.0.0.1).
    workers
        Worker processes (default: the CPUs available, at most one per recording; at most
        :data:`MAX_WORKERS_PER_CPU` per CPU available, unless ``scheduler`` is given).
    progress
        Show a tqdm bar on stderr.

    Raises
    ------
    BadInputError
        An unknown executor, too many workers, no recording, two recordings with the same stem,
        a bad out_dir.
    """
    if executor not in EXECUTORS:
        raise BadInputError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if scheduler and executor != "dask":
        raise BadInputError("--scheduler needs --executor dask")
    if workers is not None and workers < 1:
        raise BadInputError(f"--workers must be >= 1, got {workers}")
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if workers is not None and not scheduler and workers > MAX_WORKERS_PER_CPU * cpus:
        raise BadInputError(f"--workers {workers}: at most {MAX_WORKERS_PER_CPU * cpus} worker "
                            f"processes here ({MAX_WORKERS_PER_CPU} per CPU, {cpus} CPUs available)")
    paths = resolve_inputs(list(inputs))
    if not paths:
        raise BadInputError("no recording (*.mcap) found in the inputs")
    stems: dict[str, str] = {}
    for p in paths:
        stem = Path(p).stem
        if stem in stems:
            raise BadInputError(f"{p} and {stems[stem]} have the same stem {stem!r}; their results "
                                "would share one file")
        stems[stem] = p
    out = os.fspath(out_dir)
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as error:
        raise BadInputError(f"--out {out}: cannot create the directory ({error.strerror})") from None
    if not os.path.isdir(out):
        raise BadInputError(f"--out {out} is not a directory")

    start = _Start(_EXECUTORS[executor](workers or max(1, min(len(paths), cpus)), scheduler))
    cache = load_cache(out)
    if any(Path(p).stem not in cache for p in paths):
        start.begin()  # certain work: the workers start while the cached inputs are hashed
    try:
        return _batch(paths, out, options=options, executor=executor, start=start, cache=cache,
                      progress=progress)
    finally:
        start.close()


class _Start:
    """An executor's start-up in a background thread, begun at most once (:meth:`begin` early
    when work is certain, else by :meth:`wait` when the first recording needs it)."""

    def __init__(self, engine: _Executor) -> None:
        self.engine = engine
        self._pool: Any = None
        self._future: Any = None

    def begin(self) -> None:
        if self._future is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="kneerig-batch-start")
            self._future = self._pool.submit(self.engine.start)

    def wait(self) -> _Executor:
        """The started executor (its start-up error, e.g. no 'distributed', raised here)."""
        self.begin()
        self._future.result()
        return self.engine

    def close(self) -> None:
        if self._future is not None:
            try:
                self._future.result()
            except BaseException:  # noqa: BLE001 - a start that failed has nothing more to close
                pass
            self._pool.shutdown(wait=True)
        self.engine.close()


def _batch(paths: list[str], out: str, *, options: Any, executor: str, start: _Start,
           cache: dict[str, Any], progress: bool) -> BatchReport:
    report = BatchReport()
    entries: dict[str, dict[str, Any]] = {}
    todo: list[str] = []
    keys: dict[str, tuple[str, str] | None] = {}
    from kneerig.inputs import sha256_file

    for p in paths:
        stem = Path(p).stem
        entry: dict[str, Any] = {"recording": p, "stem": stem}
        entries[p] = entry
        if stem not in cache:
            # no result to validate: computed, and keyed by the SHA-256 that identify itself
            # takes of the file it reads (one hash per file, of exactly what was reduced)
            keys[p] = None
            todo.append(p)
            continue
        try:
            sha = sha256_file(p)
        except KneerigError as error:  # missing, a directory, a FIFO: that recording's error
            _fail(out, p, str(error), entry, report)
            continue
        except OSError as error:
            _fail(out, p, f"{p}: cannot read ({error.strerror or error})", entry, report)
            continue
        key = cache_key(p, sha, options)
        keys[p] = (key, sha)
        result = os.path.join(out, f"{stem}.json")
        old = cache.get(stem, {})
        if old.get("key") == key and _file_sha(result) == old.get("result_sha256"):
            entry.update(status="cached", result=result)
            report.cached += 1
        else:
            todo.append(p)

    last_save = time.monotonic()
    bar = None
    try:
        if todo:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc=f"identify ({executor})", unit="rec",
                       file=sys.stderr, disable=not progress)
            for p, text, error in start.wait().run(todo, options):
                stem = Path(p).stem
                entry = entries[p]
                if error is not None:
                    _fail(out, p, error, entry, report)
                    cache.pop(stem, None)
                else:
                    result = os.path.join(out, f"{stem}.json")
                    _write(out, p, f"{stem}.json", text, option="result")
                    _remove(os.path.join(out, f"{stem}.error"))
                    key, sha = keys[p] or _key_of_result(p, text, options)
                    cache[stem] = {"key": key, "input": p, "input_sha256": sha,
                                   "result_sha256": _text_sha(text), "session": _session_of(p)}
                    entry.update(status="computed", result=result)
                    report.computed += 1
                bar.update(1)
                if time.monotonic() - last_save > _CACHE_SAVE_INTERVAL_S:
                    _save_cache(out, cache)
                    last_save = time.monotonic()
    finally:
        if bar is not None:
            bar.close()
        _save_cache(out, cache)
    report.results = [entries[p] for p in paths]
    return report


def _write(out: str, recording: str, name: str, text: str, *, option: str) -> None:
    from kneerig.outputs import OutputTransaction

    with OutputTransaction(inputs=[("REC", recording)], force=True) as tx:
        tx.write_text(option, os.path.join(out, name), text)


def _fail(out: str, path: str, error: str, entry: dict[str, Any], report: BatchReport) -> None:
    line = " ".join(error.split())
    stem = Path(path).stem
    _write(out, path, f"{stem}.error", line + "\n", option="error")
    entry.update(status="failed", error=line, error_file=os.path.join(out, f"{stem}.error"))
    report.failed += 1


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


__all__ = ["EXECUTORS", "CACHE_NAME", "BatchReport", "batch_identify", "cache_key", "identify_text",
           "load_cache", "resolve_inputs", "run_one"]
