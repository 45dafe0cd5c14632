"""Parallel batches and solver calls in other processes.

`choose_backend` picks threads or worker processes for a batch; `_ParallelMixin` holds MPC's batch
methods (solve_batch, parallel_map, _process_map, close); `_WorkerProcess` is a process forked for
batches, `_GuardProcess` one that makes a thread's calls of GUARDED_SOLVERS so they can be killed.
"""

from __future__ import annotations

import collections
import concurrent.futures
import ctypes
import itertools
import multiprocessing
import os
import pickle
import queue
import signal
import threading
import time
import warnings
import weakref
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from .buffers import _BUILD_LOCK
from .solution import Solution

if TYPE_CHECKING:
    from .mpc import MPC

# Parallel batches (MPC.solve_batch, MPC.policy_vjps_batch): threads, or worker processes forked from this
# one, which pay where Python holds the GIL for most of an item's time (docs/fast_by_default.md)
PARALLEL_BACKENDS = ("threads", "processes")
AUTO_BACKEND = "auto"  # backend="auto", the default of batches: choose_backend picks one of PARALLEL_BACKENDS per batch
# choose_backend: batches of sqp_hpipm_direct solves this large go to worker processes. Measured (MPCLayer forward +
# backward, cold states, 2 workers, samples/s threads vs processes): hvac batch 32 590 vs 518, 64 464 vs 552,
# 128 398 vs 534; linear_system N 40 batch 32 540 vs 519, 256 (benchmarks/batch_throughput.py) 478 vs 578
PROCESS_AUTO_MIN_BATCH = 64
PROCESS_MIN_ITEMS = 8  # items per worker below which a batch stays in this process (a round trip is ~1 ms)
PROCESS_MIN_CHUNK, PROCESS_MAX_CHUNK = 4, 16  # items sent to a worker process at a time (see _process_map)
FORK_AVAILABLE = "fork" in multiprocessing.get_all_start_methods()
# the MPCs that have worker processes, by id: a worker, forked from this process, finds its copy here
_FORKED_MPCS: "weakref.WeakValueDictionary[int, MPC]" = weakref.WeakValueDictionary()


def choose_backend(solver: str, workers: int, batch: int) -> str:
    """The parallel backend of a batch with backend "auto": worker processes for batches of at least
    PROCESS_AUTO_MIN_BATCH sqp_hpipm_direct solves (its SQP loop and the KKT solves hold the GIL),
    threads otherwise (CasADi's solvers release the GIL; small batches do not repay the round trips)."""
    if workers > 1 and batch >= PROCESS_AUTO_MIN_BATCH and solver == "sqp_hpipm_direct" and FORK_AVAILABLE:
        return "processes"
    return "threads"


class _ParallelMixin:
    """MPC's batches over threads and worker processes, and its guard processes (state: see MPC.__init__)."""

    def solve_batch(self, S: Any, theta: Any = None, actions: Any = None, p: Any = None,
                    warm_starts: Sequence[Solution | None] | None = None, workers: int = 1,
                    p_stage: Any = None, backend: str = AUTO_BACKEND) -> list[Solution]:
        """Solve for each row of S (B, nx); results equal sequential `solve` calls.

        actions: None or (B, nu) (Q-problems); theta, p: one value for all, or per-sample
        arrays (B, n_theta) / (B, n_p) (sample i is solved at row i, on either backend: each
        solve already takes θ and p in its NLP's parameter vector, so nothing is built per
        θ; warm starts work as for one θ); p_stage: one value for all (as in `solve`) or
        per-sample (B, N+1, n_p_stage); warm_starts: None or a list of B Solutions/None.
        workers > 1 spreads the solves over that many threads (backend "threads": CasADi's
        solvers release the GIL while they solve; each thread has its own solver instances), or
        over this process and workers - 1 worker processes (backend "processes", see
        `_process_map`; batches of fewer than PROCESS_MIN_ITEMS per worker stay in this process).
        Processes pay when Python holds the GIL for most of a solve
        (sqp_hpipm_direct, whose loop is Python; see PARALLEL_BACKENDS); backend "auto" (default)
        takes `choose_backend(self.solver, workers, B)`.
        """
        self._check_backend(backend)
        S = np.asarray(S, dtype=float)
        if S.ndim != 2 or S.shape[1] != self.nx:
            raise ValueError(f"S has shape {S.shape}, expected (B, {self.nx})")
        B = S.shape[0]
        if backend == AUTO_BACKEND:
            backend = choose_backend(self.solver, workers, B)

        def per_sample(value: Any, n: int, parse, name: str) -> list:
            """B parameter vectors (n,): one shared by every sample (None, a dict or (n,)) or row i of
            a (B, n) array for sample i (the solves differ only in their parameter vector P)."""
            if value is None or isinstance(value, Mapping):
                one = parse(value)
                return [one] * B
            arr = np.asarray(value, dtype=float)
            if arr.ndim == 2:
                if arr.shape != (B, n):
                    raise ValueError(f"{name} has shape {arr.shape}, expected ({B}, {n}): one row per state of S "
                                     f"({B} states), or ({n},) for all of them")
                bad_rows = np.flatnonzero(~np.isfinite(arr).all(axis=1))
                if bad_rows.size:
                    raise ValueError(f"{name} contains NaN or inf in rows {bad_rows[:10].tolist()}")
                return [parse(row) for row in arr]
            if arr.ndim != 1:
                raise ValueError(f"{name} has shape {arr.shape}, expected ({n},) for all states or ({B}, {n}), "
                                 "one row per state of S")
            one = parse(arr)
            return [one] * B

        thetas = per_sample(theta, self.n_theta, self._parse_theta, "theta")
        ps = per_sample(p, self.n_p, self._parse_p, "p")
        if actions is None:
            acts = [None] * B
        else:
            actions = np.asarray(actions, dtype=float)
            if actions.shape != (B, self.nu):
                raise ValueError(f"actions has shape {actions.shape}, expected ({B}, {self.nu})")
            acts = list(actions)
        if warm_starts is None:
            warm_starts = [None] * B
        if len(warm_starts) != B:
            raise ValueError(f"warm_starts has {len(warm_starts)} entries, expected {B}")
        if p_stage is not None and not isinstance(p_stage, Mapping) and np.ndim(p_stage) == 3:
            p_stage = np.asarray(p_stage, dtype=float)
            if p_stage.shape != (B, self.N + 1, self.n_p_stage):
                raise ValueError(f"p_stage has shape {p_stage.shape}, expected (B, N+1, n_p_stage) = "
                                 f"({B}, {self.N + 1}, {self.n_p_stage})")
            p_stages = [self._parse_p_stage(row) for row in p_stage]
        else:
            p_stages = [self._parse_p_stage(p_stage)] * B
        jobs = list(zip(S, thetas, acts, ps, warm_starts, p_stages))
        if backend == "processes":
            return self._process_map("solve", jobs, workers)
        return self.parallel_map(lambda job: self.solve(*job), jobs, workers)

    @staticmethod
    def _check_backend(backend: str) -> None:
        if backend not in (AUTO_BACKEND,) + PARALLEL_BACKENDS:
            raise ValueError(f"unknown parallel backend {backend!r}; choose from {(AUTO_BACKEND,) + PARALLEL_BACKENDS}")

    def _process_map(self, method: str, items: Sequence[tuple], workers: int) -> list:
        """[getattr(self, method)(*item) for item in items] over this process and workers - 1
        worker processes, scheduled dynamically: the workers get contiguous chunks that shrink
        as the batch runs out (guided scheduling, PROCESS_MIN_CHUNK to PROCESS_MAX_CHUNK items), each holding
        up to two (one to work on, one waiting in its pipe), and this process takes the next item
        itself, serving the workers after each. So whoever runs faster does more: on this 2-core
        VM one core ran these solves up to 2x as fast as the other (pinned processes, ad hoc).

        The workers are forked from this process on first use and kept: each has a copy of this
        MPC as it was then (its solvers included), so every input a solve depends on travels
        with the item (solve_batch parses θ, p and p_stage here), and a change of the solver
        settings (solver, tol, max_iter, fallback, active_set_tol) forks new workers. Items and
        results are pickled (a linear_system N = 40 Solution is ~10 kB). Runs in this process
        alone when workers ≤ 1, the batch has fewer than PROCESS_MIN_ITEMS items per worker,
        the platform has no fork, or in a worker itself. A worker that dies or raises hands its
        items back to this process, with a warning; this MPC then uses threads.
        """
        items = list(items)
        workers = max(1, min(int(workers), len(items) // PROCESS_MIN_ITEMS))
        if workers > 1 and not self._processes_usable():
            return self.parallel_map(lambda item: getattr(self, method)(*item), items, workers)
        if workers == 1 or os.getpid() != self._owner_pid:
            return [getattr(self, method)(*item) for item in items]
        pool = list(self._worker_processes(workers - 1))
        results: list = [None] * len(items)
        start = 0
        inflight: dict[_WorkerProcess, collections.deque] = {worker: collections.deque() for worker in pool}
        interrupted = False

        def next_chunk() -> range:
            nonlocal start
            size = min(max(PROCESS_MIN_CHUNK, (len(items) - start) // (4 * workers)), PROCESS_MAX_CHUNK)
            chunk = range(start, min(start + size, len(items)))
            start = chunk.stop
            return chunk

        def run_here(chunk: range) -> None:
            for i in chunk:
                results[i] = getattr(self, method)(*items[i])

        def fail(worker: _WorkerProcess, err: Exception) -> None:
            """Take the worker's chunks back and stop using it (after MPC.interrupt(): kill it; its
            items then fail at once here, and the next batch forks new workers)."""
            nonlocal interrupted
            if isinstance(err, _GuardInterrupted):
                interrupted = True
                worker.process.kill()
            else:
                if not self._processes_failed:
                    warnings.warn(f"an MPC worker process failed ({err!r}); its items are solved in this process, "
                                  "and this MPC uses threads from now on", RuntimeWarning, stacklevel=4)
                self._processes_failed = True
            pool.remove(worker)
            for chunk in inflight.pop(worker):
                run_here(chunk)

        def serve(worker: _WorkerProcess, wait: bool) -> None:
            """Read the worker's finished chunks (all of them if `wait`) and top it up to two."""
            try:
                while inflight[worker] and (wait or worker.ready()):
                    chunk = inflight[worker][0]
                    for i, result in zip(chunk, worker.result(self._interrupt), strict=True):
                        results[i] = result
                        if method == "solve":  # counted in the worker's copy of this MPC, not here
                            self._count(result)
                    inflight[worker].popleft()
                while not wait and len(inflight[worker]) < 2 and start < len(items):
                    chunk = next_chunk()
                    inflight[worker].append(chunk)
                    worker.submit(method, [items[i] for i in chunk])
            except Exception as err:  # the worker died or raised
                fail(worker, err)

        for worker in list(pool):
            serve(worker, wait=False)
        while start < len(items):  # this process takes one item at a time, serving the workers in between
            start += 1
            run_here(range(start - 1, start))
            for worker in list(pool):
                serve(worker, wait=False)
        for worker in list(pool):
            serve(worker, wait=True)
        if self._processes_failed or interrupted:
            self.close()
        return results

    def _processes_usable(self) -> bool:
        """Whether batches can go to worker processes: the platform forks and no worker failed."""
        return FORK_AVAILABLE and not self._processes_failed

    def _worker_processes(self, n: int) -> list["_WorkerProcess"]:
        """n worker processes forked from this process (see `_process_map`)."""
        config = (n, self.solver, self.tol, self.max_iter, self.fallback, self.active_set_tol, self.time_limit)
        if self._processes is None or self._processes_config != config:
            self.close()
            _FORKED_MPCS[id(self)] = self
            with _BUILD_LOCK:  # fork while no thread is building a CasADi Function
                self._processes = [_WorkerProcess(id(self)) for _ in range(n)]
            self._processes_config = config
        return self._processes

    def parallel_map(self, fn, items: Sequence, workers: int) -> list:
        """[fn(item) for item in items], spread over `workers` threads (the calling thread and a
        pool kept between calls), each taking the next item when it is done with one.
        fn must only call this MPC's solves and sensitivities (they are thread-safe)."""
        items = list(items)
        workers = max(1, min(int(workers), len(items)))
        if workers == 1 or getattr(self._thread_local, "in_pool", False):  # no nested pools (deadlock)
            return [fn(item) for item in items]
        if self._pool is None or self._pool_workers < workers - 1:
            self.close()
            self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers - 1, thread_name_prefix="mpc")
            self._pool_workers = workers - 1
        results: list = [None] * len(items)
        next_index = itertools.count()  # next() on it is atomic under the GIL

        def work(in_pool: bool) -> None:
            self._thread_local.in_pool = in_pool
            try:
                for i in iter(next_index.__next__, None):
                    if i >= len(items):
                        return
                    results[i] = fn(items[i])
            finally:
                self._thread_local.in_pool = False

        futures = [self._pool.submit(work, True) for _ in range(workers - 1)]
        work(False)
        for future in futures:
            future.result()
        return results

    def close(self) -> None:
        """Shut down the threads and worker processes of solve_batch and parallel_map, if any."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            self._pool_workers = 0
        if self._processes is not None:
            for worker in self._processes:
                worker.close()
            self._processes = None
        with self._count_lock:
            guards, self._guards = self._guards, []
        for guard in guards:
            guard.close()

    def _guard_process(self, key: tuple) -> "_GuardProcess":
        """The calling thread's guard process, forked anew if it has none, is not this process's
        (a worker process forked from it), died, or lacks the solver `key` (built here first)."""
        guard = getattr(self._thread_local, "guard", None)
        if guard is None or not guard.usable(key):
            if guard is not None:
                guard.close()
            with self._count_lock:
                self._guards = [g for g in self._guards if g is not guard]
            guard = _GuardProcess(self, set(self._thread_local.solvers))
            self._thread_local.guard = guard
            with self._count_lock:
                self._guards.append(guard)
        return guard


# --------------------------------------------------------------------------------------
# Worker processes (batches) and guard processes (GUARDED_SOLVERS)
# --------------------------------------------------------------------------------------


class _WorkerProcess:
    """A process forked from this one that runs methods of its copy of an MPC on lists of items
    over a pipe (MPC._process_map): requests are answered one at a time, in order, and several
    may be outstanding (`pending`). It ignores Ctrl-C (the parent handles it) and ends with the
    parent (daemon) or on `close`.

    Requests are written to the pipe by a helper thread: a pipe holds 64 kB, so writing the
    Solutions of a chunk waits for the worker to read them, and the caller can meanwhile work on
    its own chunk (the write releases the GIL)."""

    POLL_S = 0.05  # how often `result` checks MPC.interrupt() and that the process is alive while it waits

    def __init__(self, mpc_id: int) -> None:
        context = multiprocessing.get_context("fork")
        self.conn, child_end = context.Pipe()
        self.process = context.Process(target=_worker_loop, args=(child_end, mpc_id), daemon=True,
                                       name="mpc-worker")
        self.process.start()
        child_end.close()
        self.pending = 0  # requests sent whose results have not been read
        self.items_sent = 0  # items of all requests so far
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._send_error: BaseException | None = None
        self._sender = threading.Thread(target=self._send_loop, name="mpc-worker-send", daemon=True)
        self._sender.start()

    def _send_loop(self) -> None:
        while (payload := self._outbox.get()) is not None:
            try:
                self.conn.send_bytes(payload)
            except BaseException as err:  # the worker is gone: reported by result()
                self._send_error = err

    def submit(self, method: str, items: list[tuple]) -> None:
        self._outbox.put(pickle.dumps((method, items), protocol=pickle.HIGHEST_PROTOCOL))
        self.pending += 1
        self.items_sent += len(items)

    def ready(self) -> bool:
        """Whether the oldest pending result can be read without waiting."""
        return self.pending > 0 and self.conn.poll(0)

    def result(self, interrupt: threading.Event | None = None) -> list:
        """The oldest pending request's results (waits for them; raises _GuardInterrupted once
        `interrupt` is set)."""
        self.pending -= 1
        while not self.conn.poll(self.POLL_S):
            if interrupt is not None and interrupt.is_set():
                raise _GuardInterrupted()
            if self._send_error is not None:
                raise RuntimeError(f"worker process {self.process.pid} did not take a request: {self._send_error!r}")
            if not self.process.is_alive():
                raise RuntimeError(f"worker process {self.process.pid} died (exit code {self.process.exitcode})")
        ok, value = self.conn.recv()  # EOFError if it died while sending
        if not ok:
            raise RuntimeError(f"worker process {self.process.pid} raised: {value}")
        return value

    def close(self) -> None:
        self._outbox.put(pickle.dumps(None))
        self._outbox.put(None)
        self._sender.join(timeout=5.0)
        self.process.join(timeout=5.0)
        if self.process.is_alive():
            self.process.terminate()
        self.conn.close()


def _worker_loop(conn: Any, mpc_id: int) -> None:
    """The body of a _WorkerProcess: receive (method, items), send back (True, results) or
    (False, the error), until None or the parent's end closes."""
    import gc
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    gc.freeze()  # the objects inherited from the parent: the collector leaves them alone (and unwritten)
    mpc = _FORKED_MPCS[mpc_id]
    while True:
        try:
            request = pickle.loads(conn.recv_bytes())
        except EOFError:
            return
        if request is None:
            return
        method, items = request
        try:
            reply = (True, [getattr(mpc, method)(*item) for item in items])
        except Exception as err:
            reply = (False, repr(err))
        conn.send(reply)


class _GuardTimeout(Exception):
    """A guarded solver call reached its deadline (the guard process was killed)."""


class _GuardInterrupted(Exception):
    """A guarded solver call was ended by MPC.interrupt() (the guard process was killed)."""


class _GuardProcess:
    """A process forked from the calling thread that makes that thread's solver calls of the
    GUARDED_SOLVERS one at a time, so that a call that overruns its deadline can be ended: the
    process is killed, and the thread's next call forks a new one (MPC._guard_process).

    The fork copies this MPC with the thread's solvers as they are (`keys`: their keys), so a
    request carries only the solver's key and its inputs, and a reply its outputs and statistics.
    A call costs ~0.9 ms more than the same solve in this process (cstr: 9.3 ms, about 10 %;
    measured: 0.25 ms from the request to the solve's start in the guard, 0.4 ms from its end to
    the reply read here, ~0.1 ms of both pickling; the rest is the processes' wake-ups on these
    VMs, which busy polling here did not shorten). The process ignores
    SIGINT and SIGTERM (the parent handles them) and dies with the parent (PR_SET_PDEATHSIG)."""

    POLL_S = 0.05  # how often a waiting call checks MPC.interrupt() [s]

    def __init__(self, mpc: "MPC", keys: set) -> None:
        self.conn, child_end = multiprocessing.Pipe()
        self.keys, self.owner, self.exitcode = keys, os.getpid(), None
        with _BUILD_LOCK:  # fork while no thread is building a CasADi Function
            # os.fork, not multiprocessing.Process: a worker process of solve_batch (a daemon) may not
            # start Processes, and it needs guards of its own
            self.pid = os.fork()
        if self.pid == 0:  # the guard process
            code = 1
            try:
                self.conn.close()
                _guard_loop(child_end, mpc)
                code = 0
            finally:
                os._exit(code)
        child_end.close()

    def is_alive(self) -> bool:
        if self.exitcode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.exitcode = os.waitstatus_to_exitcode(status)
        return self.exitcode is None

    def usable(self, key: tuple) -> bool:
        return os.getpid() == self.owner and key in self.keys and self.is_alive()

    def call(self, key: tuple, inputs: dict, deadline: float, interrupt: threading.Event) -> tuple[dict, dict]:
        """The solver's (outputs, stats) for `inputs`; raises _GuardTimeout once time.perf_counter()
        passes `deadline`, _GuardInterrupted once `interrupt` is set, RuntimeError if it failed."""
        self.conn.send_bytes(pickle.dumps((key, inputs), protocol=pickle.HIGHEST_PROTOCOL))
        while not self.conn.poll(min(self.POLL_S, max(deadline - time.perf_counter(), 0.0))):
            if interrupt.is_set():
                self.close()
                raise _GuardInterrupted()
            if time.perf_counter() >= deadline:
                self.close()
                raise _GuardTimeout()
            if not self.is_alive():
                raise RuntimeError(f"the solver's guard process died (exit code {self.exitcode})")
        try:
            ok, value = pickle.loads(self.conn.recv_bytes())
        except EOFError:
            raise RuntimeError("the solver's guard process died") from None
        if not ok:
            raise RuntimeError(value)
        return value

    def close(self) -> None:
        """End the process at once (it may be in the middle of a call that never ends)."""
        if os.getpid() == self.owner and self.is_alive():
            os.kill(self.pid, signal.SIGKILL)
            self.exitcode = os.waitstatus_to_exitcode(os.waitpid(self.pid, 0)[1])
        self.conn.close()


def _guard_loop(conn: Any, mpc: "MPC") -> None:
    """The body of a _GuardProcess: receive (solver key, inputs), send back (True, (outputs,
    stats)) or (False, the error message), until the parent's end closes."""
    import gc
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:  # Linux: die with the parent, even when it is killed
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    gc.freeze()
    solvers = mpc._thread_local.solvers
    while True:
        try:
            key, inputs = pickle.loads(conn.recv_bytes())
        except EOFError:
            return
        try:
            res, stats = solvers[key](**inputs)
            reply = (True, (res, {k: v for k, v in stats.items() if isinstance(v, (bool, int, float, str))}))
        except Exception as err:  # noqa: BLE001 (a solver plugin's exception goes back to the caller)
            reply = (False, f"{type(err).__name__}: {str(err).splitlines()[-1][:200] if str(err) else ''}")
        conn.send_bytes(pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL))
