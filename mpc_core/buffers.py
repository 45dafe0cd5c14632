"""CasADi Functions evaluated on numpy arrays allocated once (Function.buffer), and the lock under
which every Function built on first use is built."""

from __future__ import annotations

import threading
from typing import Any

import casadi as ca
import numpy as np

# CasADi's symbolic construction is not thread-safe: every Function built on first use (solvers,
# stage blocks, sensitivity pipelines) is built while holding this lock
_BUILD_LOCK = threading.RLock()


class _FunctionBuffer:
    """A Function evaluated on numpy arrays allocated once (CasADi's Function.buffer): `inputs[i]`
    and `outputs[i]` hold the nonzeros (column-major); `()` evaluates in place. The one wrapper
    of Function.buffer: _SolverBuffer, _BufferedFunction and _StructuredSQP use it."""

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self._buffer, self._evaluate = fn.buffer()
        self.inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outputs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, a in enumerate(self.inputs):
            self._buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(a))

    def __call__(self) -> None:
        self._evaluate()
        if self._buffer.ret() != 0:
            raise RuntimeError(f"{self.fn.name()} failed (return code {self._buffer.ret()})")

    def stats(self) -> dict:
        """The statistics in the buffer's memory (timers and call counters summed over calls)."""
        return self._buffer.stats()


class _SolverBuffer:
    """An nlpsol evaluated on numpy arrays allocated once (Function.buffer): a keyword call
    converts its eight inputs and five outputs between numpy and CasADi, ~0.2 ms per solve
    for chain_mass (n_mass=3, N=10), a fifth of a warm solve. One instance per thread (an
    nlpsol keeps per-call state); `stats()` are the last call's (the buffer's memory sums its
    timers and call counters over calls: they are differenced).

    f(**inputs) -> ({output name: new array}, stats); inputs not given are zero (lam_x0, lam_g0).
    """

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self._buffer = _FunctionBuffer(fn)
        self._in = {fn.name_in(i): a for i, a in enumerate(self._buffer.inputs)}
        self._out = {fn.name_out(i): a for i, a in enumerate(self._buffer.outputs)}
        self._raw: dict = {}  # the buffer memory's statistics after the last call and before it
        self._raw_before: dict = {}

    def __call__(self, **inputs: np.ndarray) -> tuple[dict[str, np.ndarray], dict]:
        unknown = set(inputs) - set(self._in)
        if unknown:
            raise ValueError(f"{self.fn.name()}: unknown inputs {sorted(unknown)}")
        for name, buf in self._in.items():
            buf[:] = inputs[name] if name in inputs else 0.0
        self._buffer()
        self._raw_before, self._raw = self._raw, self._buffer.stats()
        return {name: out.copy() for name, out in self._out.items()}, self._raw  # iter_count etc.: this call's

    def stats(self) -> dict:
        """The last call's statistics, timers and call counters included."""
        return {key: value - self._raw_before.get(key, 0) if key.startswith(("t_wall_", "t_proc_", "n_call_"))
                else value for key, value in self._raw.items()}


class _BufferedFunction:
    """A Function with dense inputs and outputs, evaluated on numpy arrays allocated once
    (CasADi's Function.buffer). A plain call converts every input number to CasADi (~0.1 µs
    each) and sets up the work vectors anew; for the policy-sensitivity pipeline of chain_mass
    (n_mass=5, N=40) that was ~0.4 of its 1.2 ms. Each thread gets its own buffers.

    f(*args) -> tuple of outputs, each a new (rows, columns) array; inputs of any layout with
    the right number of entries (column-major, as CasADi).
    """

    def __init__(self, fn: ca.Function) -> None:
        if not all(fn.sparsity_in(i).is_dense() for i in range(fn.n_in())) or \
                not all(fn.sparsity_out(i).is_dense() for i in range(fn.n_out())):
            raise ValueError(f"{fn.name()}: _BufferedFunction needs dense inputs and outputs")
        self.fn = fn
        self._out_shapes = [fn.size_out(i) for i in range(fn.n_out())]
        self._local = threading.local()

    def _buffer(self) -> _FunctionBuffer:
        """The calling thread's buffer, allocated on its first call."""
        if not hasattr(self._local, "buffer"):
            with _BUILD_LOCK:
                self._local.buffer = _FunctionBuffer(self.fn)
        return self._local.buffer

    def __call__(self, *args: Any) -> tuple[np.ndarray, ...]:
        buffer = self._buffer()
        for buf, a in zip(buffer.inputs, args, strict=True):
            buf[:] = np.asarray(a, float).ravel(order="F")
        buffer()
        return tuple(out.reshape(shape, order="F").copy() for out, shape in zip(buffer.outputs, self._out_shapes))
