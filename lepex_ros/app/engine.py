"""Where the offline runs of ``lepex campaign`` and ``lepex sweep`` execute (issue 15, item 2).

``--engine local|dask [--scheduler ADDRESS] [--workers N] [--batch B]``

- ``local`` (default): ``--workers 1`` runs everything in this process; more workers run in a
  :class:`concurrent.futures.ProcessPoolExecutor` (``spawn``: fresh interpreters, no forked threads).
- ``dask``: Dask distributed. Without ``--scheduler`` a :class:`distributed.LocalCluster` of
  ``--workers`` single-threaded worker processes is started inside the command and closed after it
  (nothing to set up); with ``--scheduler tcp://HOST:8786`` the runs go to that cluster (started with
  ``dask scheduler`` on one machine and ``dask worker tcp://HOST:8786 --nthreads 1`` on each, every
  machine with this package installed: docs/campaign.md).
- ``--batch B``: B runs per submitted task (fewer, larger tasks: less scheduling per run). A command
  that passes ``batch_fn`` (campaign, sweep) runs a task's runs that can share one
  :class:`~lepex_ros.core.batch_loop.BatchLoop` (same plant kind, period, sub-steps, integrator,
  length; the default adaptive law) vectorised, B closed loops per tick, and the rest one after the
  other; ``batch_fn`` absent, B changes only the overhead.

Every run is deterministic in its inputs (all draws seeded), and results are put back in task order,
so the numbers do not depend on the engine or the worker count; the batch loop equals the scalar
loop to float rounding (<= 1e-9 N, test_batch_loop.py), so B > 1 changes the figures by rounding
only (test_engine.py runs local vs dask and B = 1, 2, 3 and compares: exactly at B = 1, to 1e-9
relative with the batch loop). A :class:`ChunkStore` writes each finished batch to disk
at once (CSV for people, JSON for an exact ``--resume``), atomically, so a campaign stopped by
Ctrl-C, a kill or a power cut resumes without redoing what finished.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["ENGINES", "ChunkStore", "EngineSpec", "add_engine_options", "default_workers", "engine_from_args",
           "fingerprint", "run_tasks"]

ENGINES = ("local", "dask")


def default_workers() -> int:
    """The CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class EngineSpec:
    """How to run: engine name, workers (None: the CPUs here), scheduler address, runs per task."""

    engine: str = "local"
    workers: int | None = None
    scheduler: str | None = None
    batch: int = 1

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"--engine: got {self.engine!r}; allowed: {', '.join(ENGINES)}")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"--workers: got {self.workers}; allowed: integer >= 1")
        if self.batch < 1:
            raise ValueError(f"--batch: got {self.batch}; allowed: integer >= 1")
        if self.scheduler is not None and self.engine != "dask":
            raise ValueError(f"--scheduler {self.scheduler!r} needs --engine dask (got --engine {self.engine})")

    @property
    def n_workers(self) -> int:
        return default_workers() if self.workers is None else self.workers

    def describe(self) -> str:
        if self.engine == "dask" and self.scheduler:
            return f"dask scheduler {self.scheduler}, batch {self.batch}"
        return f"{self.engine}, {self.n_workers} worker(s), batch {self.batch}"

    def as_dict(self) -> dict:
        return {"engine": self.engine, "workers": self.n_workers if self.scheduler is None else None,
                "scheduler": self.scheduler, "batch": self.batch}


def add_engine_options(p, *, workers_aliases: Sequence[str] = ()) -> None:
    """``--engine``, ``--scheduler``, ``--workers`` (plus ``workers_aliases``, e.g. sweep's ``--jobs``), ``--batch``."""
    p.add_argument("--engine", choices=ENGINES, default="local",
                   help="local: this machine's processes; dask: Dask distributed (a LocalCluster started here, "
                        "or --scheduler)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="with --engine dask: a running scheduler (e.g. tcp://10.0.0.5:8786) instead of a LocalCluster")
    p.add_argument(*workers_aliases, "--workers", dest="workers", type=int, default=None, metavar="N",
                   help="worker processes (default: the CPUs available; 1 with --engine local: in this process)")
    p.add_argument("--batch", type=int, default=1, metavar="B",
                   help="runs per submitted task (default 1); runs that can, share one vectorised batch loop "
                        "(the numbers change by float rounding only, <= 1e-9 N)")


def engine_from_args(args) -> EngineSpec:
    return EngineSpec(args.engine, args.workers, args.scheduler, args.batch)


def fingerprint(doc: Any) -> str:
    """sha256 of a JSON-able description of what a campaign computes (its identity for ``--resume``)."""
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


# --------------------------------------------------------------------------- the chunk store

class ChunkStore:
    """Finished results on disk: ``DIR/manifest.json`` (what is computed, its fingerprint) and one
    ``part-NNNNN.csv`` + ``part-NNNNN.json`` per finished batch, each holding its tasks' indices.

    Written with a temporary file and :func:`os.replace`, so a part is complete or absent. ``open``
    refuses a directory holding another campaign's parts (the error names the inputs that differ).
    """

    def __init__(self, directory: Path, identity: dict, columns: Sequence[str]):
        self.dir = Path(directory)
        self.identity = identity
        self.fp = fingerprint(identity)
        self.columns = list(columns)
        self._next = 0

    def open(self, resume: bool) -> dict[int, dict]:
        """Prepare the directory; with ``resume`` return the finished results {task index: result}."""
        manifest = self.dir / "manifest.json"
        if self.dir.exists() and any(self.dir.iterdir()):
            if not resume:
                raise ValueError(f"{self.dir}: holds the results of an earlier run; pass --resume to continue it, "
                                 f"or choose another --chunks directory / delete it")
            try:
                old = json.loads(manifest.read_text())
            except (OSError, ValueError) as exc:
                raise ValueError(f"{manifest}: cannot read the manifest to resume ({exc})") from None
            if old.get("fingerprint") != self.fp:
                ident = json.loads(json.dumps(self.identity, sort_keys=True, default=str))
                was = old.get("identity", {})
                diff = sorted(k for k in set(was) | set(ident) if was.get(k) != ident.get(k))
                raise ValueError(f"{self.dir}: --resume of a different campaign (differs in: {', '.join(diff) or '?'}); "
                                 f"resume with the same options, or use another --chunks directory")
        self.dir.mkdir(parents=True, exist_ok=True)
        self._write(manifest, json.dumps({"fingerprint": self.fp, "identity": self.identity}, indent=2,
                                         sort_keys=True, default=str) + "\n")
        done: dict[int, dict] = {}
        for part in sorted(self.dir.glob("part-*.json")):
            try:
                for i, r in json.loads(part.read_text())["results"]:
                    done[int(i)] = r
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{part}: unreadable result part ({exc}); delete it to rerun its runs") from None
            self._next = max(self._next, int(part.stem.split("-")[1]) + 1)
        return done

    def write(self, items: Sequence[tuple[int, dict]]) -> Path:
        """One finished batch: ``items`` = [(task index, result), ...]."""
        n = self._next
        self._next += 1
        base = self.dir / f"part-{n:05d}"
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=["task", *self.columns], extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for i, r in items:
            w.writerow({"task": i, **{k: ("" if r.get(k) is None else repr(r[k]) if isinstance(r.get(k), float)
                                          else r.get(k)) for k in self.columns}})
        self._write(base.with_suffix(".csv"), buf.getvalue())
        self._write(base.with_suffix(".json"), json.dumps({"results": [[i, r] for i, r in items]}, default=str) + "\n")
        return base

    @staticmethod
    def _write(path: Path, text: str) -> None:
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)


# --------------------------------------------------------------------------- running

def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's: running batches finish


def run_batch(fn: Callable[[Any], dict], tasks: Sequence,
              batch_fn: Callable[[Sequence], list[dict]] | None = None) -> list[dict]:
    """One submitted task: ``batch_fn(tasks)`` (several runs at once, e.g. the vectorised batch loop) when
    given and there is more than one, else ``fn`` over ``tasks`` in order (top level, so workers can import it)."""
    if batch_fn is not None and len(tasks) > 1:
        return list(batch_fn(list(tasks)))
    return [fn(t) for t in tasks]


def _dask_client(spec: EngineSpec):
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:   # pragma: no cover - distributed is in requirements.txt
        raise ValueError(f"--engine dask needs the 'distributed' package ({exc}); pip install -r requirements.txt") from None
    if spec.scheduler:
        try:
            return Client(spec.scheduler, timeout="10s"), None
        except OSError as exc:
            raise ValueError(f"--scheduler {spec.scheduler}: cannot connect ({exc})") from None
    cluster = LocalCluster(n_workers=spec.n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=logging.WARNING)
    return Client(cluster), cluster


def run_tasks(fn: Callable[[Any], dict], tasks: Sequence, spec: EngineSpec, *,
              on_error: Callable[[Any, BaseException], dict], done: dict[int, dict] | None = None,
              store: ChunkStore | None = None, weight: Callable[[Any], float] = lambda t: 1.0,
              unit: str = "run", desc: str = "", progress: bool = True,
              on_result: Callable[[dict], None] | None = None,
              batch_fn: Callable[[Sequence], list[dict]] | None = None) -> tuple[list[dict | None], bool]:
    """``fn`` over every task not in ``done``; returns (results in task order, interrupted).

    ``batch_fn``: runs a submitted batch of tasks at once (a list of results, one per task, in order);
    None: ``fn`` per task.

    A batch whose worker dies (or whose ``fn`` raises, which ``fn`` should not) gets ``on_error(task,
    exc)`` for each of its tasks. The progress bar counts ``weight`` (e.g. plant seconds) per task, so
    its rate reads in ``unit``/s. Ctrl-C: the local pool lets its running batches finish, dask's are
    cancelled; what finished is kept (and in ``store``), the missing results are ``None`` and
    ``interrupted`` is True.
    """
    from tqdm import tqdm

    results: dict[int, dict] = dict(done or {})
    todo = [i for i in range(len(tasks)) if i not in results]
    batches = [todo[k:k + spec.batch] for k in range(0, len(todo), spec.batch)]
    bar = tqdm(total=sum(weight(t) for t in tasks), initial=sum(weight(tasks[i]) for i in results), desc=desc,
               unit=unit, disable=None if progress else True, leave=False, file=sys.stderr, dynamic_ncols=True)

    def finished(idx: list[int], out: list[dict] | None, exc: BaseException | None) -> None:
        if out is None or len(out) != len(idx):
            out = [on_error(tasks[i], exc or RuntimeError("no result")) for i in idx]
        for i, r in zip(idx, out):
            results[i] = r
            if on_result is not None:
                on_result(r)
        if store is not None:
            store.write(list(zip(idx, out)))
        bar.update(sum(weight(tasks[i]) for i in idx))

    interrupted = False
    try:
        if not batches:
            pass
        elif spec.engine == "local" and (spec.n_workers <= 1 or len(batches) == 1):
            for idx in batches:
                finished(idx, run_batch(fn, [tasks[i] for i in idx], batch_fn), None)
        elif spec.engine == "local":
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=min(spec.n_workers, len(batches)), mp_context=ctx,
                                     initializer=_ignore_sigint) as pool:
                futures = {pool.submit(run_batch, fn, [tasks[i] for i in idx], batch_fn): idx for idx in batches}
                try:
                    for fut in as_completed(futures):
                        _collect(fut, futures[fut], finished)
                except KeyboardInterrupt:   # the running batches finish (the workers ignore SIGINT) and are kept
                    interrupted = True
                    pool.shutdown(wait=True, cancel_futures=True)
                    for fut, idx in futures.items():
                        if (idx[0] not in results and fut.done() and not fut.cancelled()
                                and fut.exception() is None):
                            finished(idx, fut.result(), None)
        else:
            client, cluster = _dask_client(spec)
            try:
                from distributed import as_completed as dask_completed

                futures = client.map(run_batch, [fn] * len(batches), [[tasks[i] for i in idx] for idx in batches],
                                     [batch_fn] * len(batches), pure=False)
                index = {f.key: idx for f, idx in zip(futures, batches)}
                try:
                    for fut in dask_completed(futures):
                        _collect(fut, index[fut.key], finished)
                except KeyboardInterrupt:
                    interrupted = True
                    client.cancel(futures)
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    return [results.get(i) for i in range(len(tasks))], interrupted


def _collect(fut, idx: list[int], finished) -> None:
    try:
        out = fut.result()
    except KeyboardInterrupt:
        raise
    except BaseException as exc:   # the worker died (BrokenProcessPool, a killed dask worker, ...)
        finished(idx, None, exc)
        return
    finished(idx, out, None)
