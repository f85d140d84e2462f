"""Batch identification: every recording reduced by the CLI's own function, on a swappable executor.

One pure function per recording, :func:`identify_text` (:func:`reduction.entry.identify_any`'s
document, serialized exactly as ``kneerig identify --out`` writes it), run by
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

from kneerig.errors import BadInputError, KneerigError, OptionError

EXECUTORS = ("serial", "processes", "dask")
CACHE_NAME = ".cache.json"
CACHE_FORMAT = "kneerig.batch_cache.v1"
SESSION_KEYS = ("specimen_id", "specimen_sha256", "knee_side", "flexion_deg", "condition", "series", "date", "operator")
_CACHE_SAVE_INTERVAL_S = 2.0
CONNECT_TIMEOUT = "10s"
"""How long ``--scheduler`` is tried before the batch gives up (one line, exit 2)."""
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
@dataclass(frozen=True)
class BatchInput:
    """One recording of a batch: its path (absolute, as the workers open it), the name it was
    given by (a catalog row's path, a file found in a directory) and the SHA-256 the client
    expects it to have (a catalog's ``sha256`` column; None: no expectation)."""

    path: str
    given: str
    expected_sha256: str | None = None

    @property
    def stem(self) -> str:
        return Path(self.path).stem


def identify_text(path: str, options: Any) -> tuple[str, dict[str, Any]]:
    """The result document of ``kneerig identify --out`` for ``path``, as text, and the report's
    :data:`SESSION_KEYS` from the session record the same pass read."""
    from recordings.catalog import session_columns
    from reduction.entry import identify_any

    reduction = identify_any(path, options=options)
    columns = session_columns(reduction.session)
    return (json.dumps(reduction.document, indent=1) + "\n",
            {k: columns.get(k) for k in SESSION_KEYS})


def _where() -> str:
    """``worker ADDRESS`` on a Dask worker, ``host HOSTNAME`` in any other process."""
    try:
        from distributed import get_worker

        return f"worker {get_worker().address}"
    except (ImportError, ValueError):
        import socket

        return f"host {socket.gethostname()}"


def run_one(path: str, options: Any, expected_sha256: str | None = None,
            remote: bool = False) -> tuple[str, str | None, str | None, dict[str, Any] | None]:
    """``(path, text, None, session)`` or ``(path, None, one-line error, None)``; never raises
    an Exception. The file's SHA-256 (identify's provenance: the hash of the bytes it reduced)
    must equal ``expected_sha256`` when one is given; ``remote`` (a cluster of other machines):
    an error names the worker that met it."""
    try:
        try:
            text, session = identify_text(path, options)
        except KneerigError:
            _check_sha(path, expected_sha256)  # another file than the catalog's: say that
            raise
        got = json.loads(text)["provenance"]["input_sha256"]
        if expected_sha256 is not None and got != expected_sha256:
            raise BadInputError(_hash_mismatch(path, got, expected_sha256))
        return path, text, None, session
    except KneerigError as error:
        line = str(error)
    except Exception as error:  # noqa: BLE001 - one failed recording must not stop the batch
        line = " ".join(f"{type(error).__name__}: {error}".split())
    return path, None, (f"{_where()}: {line}" if remote else line), None


def _check_sha(path: str, expected: str | None) -> None:
    """Raise the hash mismatch when ``path`` exists with another SHA-256 than ``expected``."""
    if expected is None:
        return
    got = _file_sha(path)
    if got is not None and got != expected:
        raise BadInputError(_hash_mismatch(path, got, expected))


# --------------------------------------------------------------------------------------------
# inputs, cache
# --------------------------------------------------------------------------------------------
def _catalog_rows(item: str) -> list[BatchInput]:
    """The recordings a catalog file lists: relative paths against the catalog's folder."""
    import pandas as pd

    from kneerig.inputs import open_input

    try:
        with open_input(item, label=f"catalog {item}: cannot be read") as fh:
            frame = pd.read_parquet(fh) if item.endswith(".parquet") else pd.read_csv(fh)
    except KneerigError:
        raise
    except Exception as error:  # noqa: BLE001 - pyarrow/pandas raise many kinds
        raise BadInputError(f"catalog {item}: cannot be read "
                            f"({' '.join(str(error).split())[:200]})") from None
    if "path" not in frame.columns:
        raise BadInputError(f"catalog {item} has no 'path' column")
    base = os.path.dirname(os.path.abspath(item))
    shas = frame["sha256"] if "sha256" in frame.columns else [None] * len(frame)
    out = []
    for given, sha in zip(frame["path"], shas):
        if not isinstance(given, str) or not given:
            continue
        out.append(BatchInput(os.path.normpath(os.path.join(base, given)), given,
                              _catalog_sha(item, given, sha)))
    return out


def _catalog_sha(catalog: str, given: str, sha: Any) -> str | None:
    """A catalog row's ``sha256``: None when absent (``catalog --no-sha256``), else 64 hex
    digits; anything else is refused (it would silently check nothing)."""
    import re

    import pandas as pd

    if sha is None or (not isinstance(sha, str) and pd.isna(sha)):
        return None
    if isinstance(sha, str) and re.fullmatch(r"[0-9a-f]{64}", sha):
        return sha
    raise BadInputError(f"catalog {catalog}: the sha256 of {given} is {sha!r}, not a SHA-256 "
                        "(64 hex digits); catalog the recordings again")


def resolve_inputs(items: Iterable[Any]) -> list[BatchInput]:
    """The recordings of catalogs (``.parquet``/``.csv`` files with a ``path`` column, paths
    relative to the catalog's folder, and ``sha256`` when hashed; or a catalog DataFrame: its
    paths as they are), directories (every ``*.mcap`` below) and files, in order, once each."""
    from recordings.catalog import find_recordings

    found: list[BatchInput] = []
    for item in items:
        if hasattr(item, "columns"):  # a catalog DataFrame (kneerig.catalog(...))
            if "path" not in item.columns:
                raise BadInputError("the catalog DataFrame has no 'path' column")
            shas = item["sha256"] if "sha256" in item.columns else [None] * len(item)
            found += [BatchInput(os.path.abspath(str(p)), str(p), _catalog_sha("DataFrame", str(p), s))
                      for p, s in zip(item["path"], shas) if isinstance(p, str) and p]
            continue
        item = os.fspath(item)
        if item.endswith((".parquet", ".csv")) and os.path.isfile(item):
            found += _catalog_rows(item)
        else:
            found += [BatchInput(os.path.abspath(p), p) for p in find_recordings([item])]
    seen: set[str] = set()
    return [b for b in found if not (b.path in seen or seen.add(b.path))]


def _file_sha(path: str | None) -> str | None:
    """SHA-256 of ``path``; None for no path, or a file that is gone (then nothing matches)."""
    return None if path is None else _sha_or_error(path)[0]


def cache_key(path: str, input_sha256: str, options: Any) -> str:
    """The key of a result: input hash and path, options, option files' contents, version."""
    from kneerig.version import __version__

    doc = {"input": path, "input_sha256": input_sha256, "options": options.to_dict(),
           "calibration_sha256": _file_sha(options.calibration_file),
           "geometry_sha256": _file_sha(options.geometry_file), "kneerig": __version__}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _key_of_result(path: str, text: str, options: Any) -> tuple[str, str]:
    """(cache key, input SHA-256) of a computed result: the hash identify recorded in the
    document's provenance (taken of the bytes it reduced)."""
    sha = json.loads(text)["provenance"]["input_sha256"]
    return cache_key(path, sha, options), sha


def load_cache(out_dir: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """The sidecar's ``recordings`` map (empty if missing or unreadable: then all recompute)."""
    from kneerig.jsonio import load_json_file

    try:
        doc = load_json_file(Path(out_dir) / CACHE_NAME, what="the batch cache")
    except KneerigError:
        return {}
    recs = doc.get("recordings") if isinstance(doc, dict) else None
    return {k: v for k, v in recs.items() if isinstance(v, dict)} if isinstance(recs, dict) else {}


def _text_sha(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _result_owner(out: str, stem: str,
                  cache: dict[str, Any]) -> tuple[str | None, str | None, bool]:
    """(input path, input SHA-256, exists) of the file ``out/stem.json``: the recording whose
    result it is, from the cache, else from the result's own provenance; (None, None, True) for
    a file that is not a kneerig result; exists False when there is no such file."""
    path = os.path.join(out, f"{stem}.json")
    if not os.path.lexists(path):
        return None, None, False
    entry = cache.get(stem)
    if isinstance(entry, dict) and isinstance(entry.get("input_sha256"), str):
        return entry.get("input"), entry["input_sha256"], True
    try:
        from kneerig.jsonio import load_json_file

        prov = load_json_file(path, what="a result").get("provenance") or {}
    except (KneerigError, AttributeError):
        return None, None, True
    sha = prov.get("input_sha256")
    where = prov.get("input_file")
    if not isinstance(sha, str):
        return None, None, True
    return (where if isinstance(where, str) else ""), sha, True


# --------------------------------------------------------------------------------------------
# executors: each yields run_one's tuples as they complete
# --------------------------------------------------------------------------------------------
def _warm() -> int:
    """Run once in each worker before the first recording: the imports a reduction needs (what a
    fresh interpreter spends its first second on), paid while the caller still hashes inputs."""
    import reduction.identify  # noqa: F401
    import recordings.reader  # noqa: F401

    return os.getpid()


def _end_with(pid: int) -> None:
    """In a worker process: exit when the process ``pid`` (the batch) is gone, so that a batch
    killed with SIGKILL leaves no worker computing on (their parent is the forkserver, not the
    batch, so the kernel's parent-death signal would not reach them). On Linux the worker waits
    on a pidfd of the batch, which becomes readable the moment it ends (even before it is
    reaped); elsewhere it looks once a second."""
    import select
    import threading

    def watch() -> None:
        try:
            fd = os.pidfd_open(pid)
        except ProcessLookupError:  # gone already
            os._exit(1)
        except (AttributeError, OSError):  # no pidfd here: look once a second
            fd = None
        if fd is not None:
            select.select([fd], [], [])
            os._exit(1)
        while True:
            time.sleep(1.0)
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except PermissionError:  # pid reused by another user's process: ours is gone
                os._exit(1)

    threading.Thread(target=watch, name="kneerig-batch-parent", daemon=True).start()


class _Executor:
    """``serial``: runs in the calling process. Subclasses start their workers in :meth:`start`
    (called in a background thread, so that start-up overlaps the input hashing) and
    :meth:`close` them."""

    remote = False  # workers that may run on other machines (their errors name them)

    def __init__(self, workers: int, scheduler: str | None) -> None:
        self.workers, self.scheduler = workers, scheduler

    def start(self) -> None:
        pass

    def run(self, items: list[BatchInput], options: Any) -> Iterator[tuple]:
        for b in items:
            yield run_one(b.path, options, b.expected_sha256)

    def close(self) -> None:
        pass


class _Processes(_Executor):
    def start(self) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, wait

        method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
        self.pool = ProcessPoolExecutor(max_workers=self.workers,
                                        mp_context=multiprocessing.get_context(method),
                                        initializer=_end_with, initargs=(os.getpid(),))
        wait([self.pool.submit(_warm) for _ in range(self.workers)])

    def run(self, items: list[BatchInput], options: Any) -> Iterator[tuple]:
        from concurrent.futures import as_completed

        futures = {self.pool.submit(run_one, b.path, options, b.expected_sha256): b.path
                   for b in items}
        for fut in as_completed(futures):
            yield _outcome(fut, futures[fut], "worker process")

    def close(self) -> None:
        pool = getattr(self, "pool", None)
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def check_scheduler(address: str) -> str:
    """``tcp://HOST:PORT`` (or ``HOST:PORT``, or ``tls://HOST:PORT``) of a Dask scheduler, or a
    one-line :class:`BadInputError` naming what is wrong; returns the address with its scheme."""
    import re

    text = address.strip()
    m = re.fullmatch(r"(?:(tcp|tls)://)?(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):(\d{1,5})", text)
    if m is None or not 1 <= int(m.group(3)) <= 65535:
        raise OptionError("scheduler", f"{address!r}: give a Dask scheduler's address as "
                          "tcp://HOST:PORT (port 1 to 65535)")
    return f"{m.group(1) or 'tcp'}://{m.group(2)}:{int(m.group(3))}"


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
            self.remote = True
            try:
                self.client = Client(self.scheduler, timeout=CONNECT_TIMEOUT)
            except (OSError, TimeoutError, ValueError) as error:
                why = " ".join(str(error).split())[:200] or type(error).__name__
                raise OptionError("scheduler", f"{self.scheduler}: cannot connect ({why})") from None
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

    def run(self, items: list[BatchInput], options: Any) -> Iterator[tuple]:
        from distributed import as_completed

        futures = {self.client.submit(run_one, b.path, options, b.expected_sha256, self.remote,
                                      pure=False): b.path for b in items}
        for fut in as_completed(futures):
            yield _outcome(fut, futures[fut], "dask")

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _outcome(fut: Any, path: str, where: str) -> tuple:
    """run_one's tuple, or the executor's own failure (a crashed worker, a cluster whose
    environment lacks kneerig) as that recording's one-line error."""
    try:
        return fut.result()
    except Exception as error:  # noqa: BLE001 - KeyboardInterrupt (Ctrl-C) propagates
        return path, None, " ".join(f"{where}: {type(error).__name__}: {error}".split()), None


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


def batch_identify(inputs: Iterable[Any], out_dir: str | os.PathLike[str], *, options: Any,
                   executor: str = "processes", workers: int | None = None,
                   scheduler: str | None = None, progress: bool = True,
                   force: bool = False) -> BatchReport:
    """Identify every recording of ``inputs`` into ``out_dir`` (see the module docstring).

    Parameters
    ----------
    inputs
        Catalog files or DataFrames, directories or recordings (:func:`resolve_inputs`).
    out_dir
        Result directory (created if missing; locked while the batch writes it).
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
    force
        Replace the result of another recording that has the same name (stem) in ``out_dir``;
        without it such a batch is refused before anything is computed.

    Raises
    ------
    BadInputError
        An unknown executor, a bad scheduler address, too many workers, no recording, two
        recordings with the same stem, a hidden name, a result of another recording in the way,
        a bad out_dir.
    """
    from kneerig import outputs

    if executor not in EXECUTORS:
        raise OptionError("executor", f"must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if scheduler is not None:
        scheduler = check_scheduler(scheduler)  # '' too: not an address
    if scheduler and executor != "dask":
        raise BadInputError("--scheduler needs --executor dask")
    if workers is not None and workers < 1:
        raise OptionError("workers", f"must be >= 1, got {workers}")
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if workers is not None and not scheduler and workers > MAX_WORKERS_PER_CPU * cpus:
        raise OptionError("workers", f"{workers}: at most {MAX_WORKERS_PER_CPU * cpus} worker "
                          f"processes here ({MAX_WORKERS_PER_CPU} per CPU, {cpus} CPUs available)")
    _check_option_files(options)  # a typo is one line now, not one .error per recording
    items = resolve_inputs(list(inputs))
    if not items:
        raise BadInputError("no recording (*.mcap) found in the inputs")
    stems: dict[str, str] = {}
    for b in items:
        if b.stem.startswith("."):
            raise BadInputError(f"{b.given}: a name starting with '.' cannot name a result (the "
                                f"result directory's hidden files, such as {CACHE_NAME}, are "
                                "its own); rename the recording")
        if b.stem in stems:
            raise BadInputError(f"{b.given} and {stems[b.stem]} have the same stem {b.stem!r}; "
                                "their results would share one file")
        stems[b.stem] = b.given
    out = os.fspath(out_dir)
    with outputs.transaction(inputs=[("CATALOG_OR_FILES", b.path) for b in items],
                             force=force) as tx:
        tx.directory("--out", out)
        start = _Start(_EXECUTORS[executor](workers or max(1, min(len(items), cpus)), scheduler))
        try:
            cache = load_cache(out)
            plan = _plan(items, out, options=options, cache=cache, force=force or tx.force)
            if plan.todo:
                start.begin()  # certain work: the workers start while the cached inputs are hashed
            return _batch(items, out, tx=tx, plan=plan, options=options, executor=executor,
                          start=start, cache=cache, progress=progress)
        finally:
            start.close()


def _check_option_files(options: Any) -> None:
    """Read ``--calibration`` and ``--geometry`` once, as identify will: a file that is missing,
    not a regular file or not what it must be is refused before any result is written."""
    from reduction.calibration import load_calibration_file
    from reduction.identify import load_geometry_file

    if getattr(options, "calibration_file", None) is not None:
        load_calibration_file(options.calibration_file)
    if getattr(options, "geometry_file", None) is not None:
        load_geometry_file(options.geometry_file)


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


@dataclass
class _Plan:
    """What a batch will do, decided before anything is computed: each recording's report
    entry, the ones to compute (with their cache key and SHA-256 when already hashed), and the
    ones that failed before computing (a file that cannot be read, a hash unlike the catalog's)."""

    entries: dict[str, dict[str, Any]]
    todo: list[BatchInput]
    keys: dict[str, tuple[str, str] | None]
    failed: list[tuple[BatchInput, str]]
    stale: list[BatchInput] = field(default_factory=list)  # cached: an old .error to remove


def _sha_or_error(path: str) -> tuple[str | None, str | None]:
    """``(SHA-256, None)`` of ``path``, or ``(None, one-line why)`` when it cannot be read."""
    from kneerig.inputs import sha256_file

    try:
        return sha256_file(path), None
    except KneerigError as error:  # missing, a directory, a FIFO: that recording's error
        return None, str(error)
    except OSError as error:
        return None, f"{path}: cannot read ({error.strerror or error})"


def _plan(items: list[BatchInput], out: str, *, options: Any, cache: dict[str, Any],
          force: bool) -> _Plan:
    """Hash what the cache or an existing result needs, and refuse up front (unless ``force``)
    a batch that would replace the result of a different recording: an existing
    ``<stem>.json`` whose input was another file (another path and another SHA-256), or a file
    of that name that is not a kneerig result."""
    entries: dict[str, dict[str, Any]] = {}
    todo: list[BatchInput] = []
    keys: dict[str, tuple[str, str] | None] = {}
    failed: list[tuple[BatchInput, str]] = []
    stale: list[BatchInput] = []
    for b in items:
        entries[b.path] = {"recording": b.path, "stem": b.stem}
        owner_path, owner_sha, exists = _result_owner(out, b.stem, cache)
        sha = error = None
        if b.stem in cache or exists:
            sha, error = _sha_or_error(b.path)
        if exists and not force:
            same_path = bool(owner_path) and _same_path(owner_path, b.path)
            if owner_sha is None and owner_path is None:
                raise BadInputError(f"--out {os.path.join(out, b.stem + '.json')} exists and is "
                                    f"not a kneerig result; the result of {b.given} would "
                                    "replace it (use --force, or another --out)")
            if not same_path and (sha is None or sha != owner_sha):
                raise BadInputError(
                    f"--out {os.path.join(out, b.stem + '.json')} is the result of another "
                    f"recording ({owner_path}, SHA-256 {owner_sha}); {b.given} has the same name "
                    "(use another --out, rename the recording, or --force to replace it)")
        if error is not None:
            failed.append((b, error))
            continue
        if sha is not None and b.expected_sha256 is not None and sha != b.expected_sha256:
            failed.append((b, _hash_mismatch(b.path, sha, b.expected_sha256)))
            continue
        if sha is None:
            # no result to validate: computed, and keyed by the SHA-256 that identify itself
            # takes of the file it reads (one hash per file, of exactly what was reduced)
            keys[b.path] = None
            todo.append(b)
            continue
        key = cache_key(b.path, sha, options)
        keys[b.path] = (key, sha)
        result = os.path.join(out, f"{b.stem}.json")
        old = cache.get(b.stem, {})
        if old.get("key") == key and _file_sha(result) == old.get("result_sha256"):
            entries[b.path].update(status="cached", result=result)
            stale.append(b)  # an older failure's .error would hide this result from study
        else:
            todo.append(b)
    return _Plan(entries, todo, keys, failed, stale)


def _same_path(a: str, b: str) -> bool:
    return os.path.realpath(a) == os.path.realpath(b)


def _hash_mismatch(path: str, got: str, expected: str) -> str:
    return (f"{path}: its SHA-256 is {got}, the catalog's is {expected} (the file changed since "
            "it was cataloged, or another file has its name)")


class _Writer:
    """The result directory's files, each a member of the batch's one directory output: staged,
    then moved into place as its result arrives (Ctrl-C keeps the finished ones); the cache
    saved atomically at most every :data:`_CACHE_SAVE_INTERVAL_S` and at the end."""

    def __init__(self, tx: Any, out: str, cache: dict[str, Any]) -> None:
        self.tx, self.out, self.cache = tx, out, cache
        self.last_save = time.monotonic()
        self.dirty = False  # the cache changed since it was read or saved

    def file(self, name: str, text: str) -> str:
        from kneerig.outputs import write_file

        tmp = self.tx.member("--out", name, replace=True)
        try:
            write_file(tmp, text, option="--out", path=os.path.join(self.out, name))
        except BaseException:
            self.tx.discard(tmp)
            raise
        self.tx.commit(tmp)
        return os.path.join(self.out, name)

    def result(self, b: BatchInput, text: str, key_sha: tuple[str, str],
               session: dict[str, Any] | None) -> str:
        path = self.file(f"{b.stem}.json", text)
        _remove(os.path.join(self.out, f"{b.stem}.error"))
        key, sha = key_sha
        self.dirty = True
        self.cache[b.stem] = {"key": key, "input": b.path, "input_sha256": sha,
                              "result_sha256": _text_sha(text), "session": session}
        return path

    def error(self, b: BatchInput, line: str) -> str:
        self.dirty = self.dirty or self.cache.pop(b.stem, None) is not None
        return self.file(f"{b.stem}.error", line + "\n")

    def save_cache(self, *, now: bool = False) -> None:
        if not self.dirty:
            return
        if now or time.monotonic() - self.last_save > _CACHE_SAVE_INTERVAL_S:
            self.dirty = False
            doc = {"format": CACHE_FORMAT, "recordings": self.cache}
            self.file(CACHE_NAME, json.dumps(doc, indent=1, sort_keys=True) + "\n")
            self.last_save = time.monotonic()


def _batch(items: list[BatchInput], out: str, *, tx: Any, plan: _Plan, options: Any,
           executor: str, start: _Start, cache: dict[str, Any], progress: bool) -> BatchReport:
    report = BatchReport()
    writer = _Writer(tx, out, cache)
    for b, error in plan.failed:
        _fail(writer, b, error, plan.entries[b.path], report)
    for b in plan.stale:
        _remove(os.path.join(out, f"{b.stem}.error"))
    report.cached = sum(1 for e in plan.entries.values() if e.get("status") == "cached")
    by_path = {b.path: b for b in plan.todo}
    bar = None
    try:
        if plan.todo:
            from tqdm import tqdm

            bar = tqdm(total=len(plan.todo), desc=f"identify ({executor})", unit="rec",
                       file=sys.stderr, disable=not progress)
            for path, text, error, session in start.wait().run(plan.todo, options):
                b = by_path[path]
                entry = plan.entries[path]
                if error is not None:
                    _fail(writer, b, error, entry, report)
                else:
                    key_sha = plan.keys[path] or _key_of_result(path, text, options)
                    entry.update(status="computed", result=writer.result(b, text, key_sha, session))
                    report.computed += 1
                bar.update(1)
                writer.save_cache()
    finally:
        if bar is not None:
            bar.close()
        writer.save_cache(now=True)
    report.results = [plan.entries[b.path] for b in items]
    return report


def _fail(writer: _Writer, b: BatchInput, error: str, entry: dict[str, Any],
          report: BatchReport) -> None:
    line = " ".join(error.split())
    entry.update(status="failed", error=line, error_file=writer.error(b, line))
    report.failed += 1


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


__all__ = ["EXECUTORS", "CACHE_NAME", "BatchReport", "batch_identify", "cache_key", "identify_text",
           "load_cache", "resolve_inputs", "run_one"]
