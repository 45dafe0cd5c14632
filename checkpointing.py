"""What the scripts' checkpoints need (mpc_td3.py, mpc_ddpg.py, mpc_q_learning.py): MPC Solutions
as tensors and plain values (so that torch.load(weights_only=True) reads them), the safe loading
of a saved file, the states of the random number generators, and SIGINT/SIGTERM that stop a
training loop instead of killing it."""

import os
import random
import signal
import threading
from dataclasses import fields
from typing import Callable

import numpy as np
import torch

from mpc_core import Solution

SOLUTION_FIELDS = [f.name for f in fields(Solution) if f.name != "_kkt"]  # _kkt: a cache


def pack_solutions(sols: list) -> dict:
    """Solutions (or None) as tensors and plain values, each distinct object once: per field, the
    arrays concatenated into one float64 tensor with their shapes and dtypes, or the plain values;
    "index" gives each entry's object (-1: None). unpack_solutions rebuilds them."""
    index, unique, seen = [], [], {}
    for sol in sols:
        if sol is not None and id(sol) not in seen:
            seen[id(sol)] = len(unique)
            unique.append(sol)
        index.append(-1 if sol is None else seen[id(sol)])
    packed = {"index": index, "n": len(unique)}
    for name in SOLUTION_FIELDS:
        values = [getattr(sol, name) for sol in unique]
        arrays = [np.asarray(v, dtype=np.float64).ravel() for v in values if isinstance(v, np.ndarray)]
        packed[name] = {
            "flat": torch.as_tensor(np.concatenate(arrays)) if arrays else torch.zeros(0, dtype=torch.float64),
            "shapes": [list(v.shape) if isinstance(v, np.ndarray) else None for v in values],
            "dtypes": [v.dtype.str if isinstance(v, np.ndarray) else None for v in values],
            "values": [None if isinstance(v, np.ndarray) else v.item() if isinstance(v, np.generic) else v for v in values],
        }
    return packed


def unpack_solutions(packed: dict) -> list:
    columns = {}
    for name in SOLUTION_FIELDS:
        field, flat, offset, column = packed[name], packed[name]["flat"].numpy(), 0, []
        for shape, dtype, value in zip(field["shapes"], field["dtypes"], field["values"]):
            if shape is None:
                column.append(value)
            else:
                size = int(np.prod(shape))
                column.append(flat[offset : offset + size].reshape(shape).astype(dtype))
                offset += size
        columns[name] = column
    unique = [Solution(**{name: columns[name][i] for name in SOLUTION_FIELDS}) for i in range(packed["n"])]
    return [None if i < 0 else unique[i] for i in packed["index"]]


def rng_states(rng: np.random.Generator, env) -> dict:
    """The states of the random number generators that the training draws from (plain values;
    the env's own np_random is restored by replaying its episode, see replay_env)."""
    version, mt, gauss = random.getstate()
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"random": [version, list(mt), gauss], "numpy": [name, keys.tolist(), pos, has_gauss, cached],
            "torch": torch.get_rng_state(), "rng": rng.bit_generator.state,
            "action_space": env.action_space.np_random.bit_generator.state}


def set_rng_states(states: dict, rng: np.random.Generator, env):
    version, mt, gauss = states["random"]
    random.setstate((version, tuple(mt), gauss))
    name, keys, pos, has_gauss, cached = states["numpy"]
    np.random.set_state((name, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(states["torch"])
    rng.bit_generator.state = states["rng"]
    env.action_space.np_random.bit_generator.state = states["action_space"]


INTERRUPT_AFTER_S = 5.0  # a step still running this long after SIGINT/SIGTERM has its solves interrupted [s]


def stop_on_signals(on_signal: Callable[[], None] | None = None) -> threading.Event:
    """SIGINT (Ctrl-C) and SIGTERM set the returned event instead of killing the run: the training
    loop stops after the current step and the run writes its checkpoint and results so far.
    If that step is still running INTERRUPT_AFTER_S later (a hung or slow solve), on_signal (e.g.
    MPC.interrupt) is called: the solve in progress ends and the step's remaining solves fail at
    once, so the run still ends and writes its checkpoint (of a step whose failed solves left it
    consistent but different from an uninterrupted run's). A step that ends in time is the same
    as without the signal, so --resume continues exactly. `release_signals` undoes it."""
    stop = threading.Event()
    stop.timer = None
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

        def handler(signum, frame):
            stop.set()
            if on_signal is not None and stop.timer is None:
                stop.timer = threading.Timer(INTERRUPT_AFTER_S, on_signal)
                stop.timer.daemon = True
                stop.timer.start()
            for sig, old in previous.items():  # a second signal acts as usual
                signal.signal(sig, old)

        for sig in previous:
            signal.signal(sig, handler)
        stop.previous = previous
    return stop


def release_signals(stop: threading.Event) -> None:
    """The signal handlers as they were before stop_on_signals, and no pending interrupt."""
    if stop.timer is not None:
        stop.timer.cancel()
    for sig, handler in getattr(stop, "previous", {}).items():
        signal.signal(sig, handler)


def load_saved(path: str, flag: str, script: str) -> dict:
    """A file that `script`.py saved, read with torch.load(weights_only=True): a pickle that would
    run code is rejected, not executed. A missing file, any other file or one written by another
    program exits with one line naming the problem (flag: the option that named the file)."""
    if not os.path.isfile(path):
        raise SystemExit(f"error: {flag} {path}: no such file")
    try:
        saved = torch.load(path, weights_only=True)
    except Exception as e:  # noqa: BLE001 (a hostile or foreign pickle, a corrupt or non-torch file)
        raise SystemExit(f"error: {flag} {path}: not loaded, it is not a model of tensors and plain values "
                         f"saved by {script}.py ({type(e).__name__})") from None
    written_by = saved.get("script") if isinstance(saved, dict) else None
    if written_by != script:
        origin = f"written by {written_by}.py" if isinstance(written_by, str) else \
            "it has no 'script' field (another program or an older version)"
        raise SystemExit(f"error: {flag} {path}: not a model of {script}.py, {origin}")
    return saved
