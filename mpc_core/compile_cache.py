"""Compiled per-stage Functions and their disk cache.

`_stage_function` builds a CasADi Function and, with jit, compiles it to C once per machine:
content-addressed libraries in `cache_dir()`, counted by `compile_stats()`. sqp_hpipm's deadline
callback is a small C library built and cached the same way.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import time
import warnings
from typing import Any

import casadi as ca

JIT_FLAGS = ["-O1"]  # C compiler flags of the compiled per-stage Functions (-O2: 5x the compile time, no faster)
CACHE_DIR_ENV = "MPC_RL_CACHE_DIR"  # environment variable that overrides the cache folder, see cache_dir()
_COMPILE_STATS = {"compiled": 0, "loaded": 0, "compile_seconds": 0.0}  # this process, see compile_stats()
_COMPILER_ID: dict[str, str] = {}  # compiler path -> its identity in cache keys (path, `--version`)
_NO_COMPILER_WARNED = False  # the "no C compiler" warning is given once per process


def cache_dir() -> str:
    """Folder of the compiled per-stage Functions: $MPC_RL_CACHE_DIR if set, else
    $XDG_CACHE_HOME/mpc-rl, else ~/.cache/mpc-rl. Each entry is a shared library named by a
    hash of its C source, compiler, flags and CasADi version (a changed problem gets a new
    entry, an unchanged one is reused by every process); delete the folder to clear it."""
    path = os.environ.get(CACHE_DIR_ENV)
    if not path:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = os.path.join(base, "mpc-rl")
    return path


def c_compiler() -> str | None:
    """The C compiler of the compiled Functions: $CC, else cc, gcc or clang on PATH; None if none."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        found = shutil.which(name) if name else None
        if found:
            return found
    return None


def compile_stats() -> dict:
    """Compiled Functions of this process: {"compiled": C compilations run, "loaded": taken
    from the disk cache, "compile_seconds": time spent compiling}."""
    return dict(_COMPILE_STATS)


def _resolve_jit(jit: bool | None) -> bool:
    """MPC's jit option as a bool: None compiles if a C compiler exists (else one warning)."""
    if jit is None:
        if c_compiler() is None:
            _warn_no_compiler()
            return False
        return True
    return bool(jit)


def _warn_no_compiler() -> None:
    global _NO_COMPILER_WARNED
    if not _NO_COMPILER_WARNED:
        _NO_COMPILER_WARNED = True
        warnings.warn("mpc_core: no C compiler found ($CC, cc, gcc or clang): the per-stage Functions run in "
                      "CasADi's virtual machine, and sensitivities and solves are several times slower. Install "
                      "a C compiler, or pass MPC(..., jit=False) to silence this warning.", RuntimeWarning,
                      stacklevel=4)


def _cache_entry(fn: ca.Function, compiler: str) -> tuple[str, str]:
    """(path of fn's library in cache_dir(), fn's generated C source)."""
    gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    gen.add(fn)
    source = gen.dump()
    return _library_path(fn.name(), source, compiler), source


def _library_path(name: str, source: str, compiler: str) -> str:
    """The path in cache_dir() of the library `name` compiled from C `source`."""
    if compiler not in _COMPILER_ID:
        try:
            version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60).stdout
        except (OSError, subprocess.SubprocessError):
            version = ""
        _COMPILER_ID[compiler] = os.path.realpath(compiler) + "\n" + (version.splitlines() or [""])[0]
    key = hashlib.sha256("\0".join([source, _COMPILER_ID[compiler], " ".join(JIT_FLAGS), ca.__version__,
                                    platform.machine()]).encode()).hexdigest()[:32]
    return os.path.join(cache_dir(), f"{name}_{key}.so")


def _compiled_function(fn: ca.Function, compiler: str) -> ca.Function:
    """fn as C code compiled to a shared library in cache_dir(), reused by later processes.

    Content-addressed: the key hashes the generated C source, the compiler, JIT_FLAGS and
    the CasADi version. The library is written under a temporary name and renamed, so
    concurrent processes never load a half-written file (at worst both compile it)."""
    name = fn.name()
    path, source = _cache_entry(fn, compiler)
    if os.path.exists(path):
        try:
            loaded = ca.external(name, path)
            _COMPILE_STATS["loaded"] += 1
            return loaded
        except RuntimeError:  # unloadable (e.g. damaged) entry: compile it again
            if os.path.exists(path):
                os.remove(path)
    return ca.external(name, _compiled_library(name, source, compiler))


def _compiled_library(name: str, source: str, compiler: str) -> str:
    """The path of C `source` compiled to a shared library in cache_dir() (compiled if not there yet)."""
    path = _library_path(name, source, compiler)
    if os.path.exists(path):
        return path
    folder = os.path.dirname(path)
    os.makedirs(folder, exist_ok=True)
    t0 = time.perf_counter()
    fd, c_file = tempfile.mkstemp(suffix=".c", prefix="." + os.path.basename(path)[:-3] + "_", dir=folder)
    so_file = c_file[:-2] + ".so"
    try:
        with os.fdopen(fd, "w") as f:
            f.write(source)
        result = subprocess.run([compiler, *JIT_FLAGS, "-fPIC", "-shared", c_file, "-o", so_file, "-lm"],
                                capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"{os.path.basename(compiler)} failed: {result.stderr.strip()[:300]}")
        os.replace(so_file, path)  # atomic: other processes see the whole library or none
    finally:
        for leftover in (c_file, so_file):
            if os.path.exists(leftover):
                os.remove(leftover)
    _COMPILE_STATS["compiled"] += 1
    _COMPILE_STATS["compile_seconds"] += time.perf_counter() - t0
    return path


# The iteration callback that bounds sqp_hpipm's time: a CasADi external Function in C that asks
# sqpmethod to stop (returns 1) once the calling thread's deadline has passed; MPC._solve_nlp sets
# the deadline before each call through `mpc_deadline_set` (ctypes, ~1 us). A Python Callback
# costs ~27 us per SQP iteration (measured), ~5 % of chain_mass's warm solves.
_DEADLINE_SOURCE = r"""
#include <time.h>
typedef long long int casadi_int;
static __thread double deadline = 1e300;
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
void mpc_deadline_set(double seconds) { deadline = now() + seconds; }
static const casadi_int s_x[3] = {NW, 1, 1}, s_g[3] = {NG, 1, 1}, s_p[3] = {NP, 1, 1}, s_1[3] = {1, 1, 1};
int NAME(const double** arg, double** res, casadi_int* iw, double* w, int mem) {
  if (res[0]) res[0][0] = now() > deadline ? 1.0 : 0.0;
  return 0;
}
casadi_int NAME_n_in(void) { return 6; }
casadi_int NAME_n_out(void) { return 1; }
const casadi_int* NAME_sparsity_in(casadi_int i) {
  switch (i) { case 0: case 3: return s_x; case 1: return s_1; case 2: case 4: return s_g; case 5: return s_p; }
  return 0;
}
const casadi_int* NAME_sparsity_out(casadi_int i) { return i == 0 ? s_1 : 0; }
int NAME_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {
  if (sz_arg) *sz_arg = 6; if (sz_res) *sz_res = 1; if (sz_iw) *sz_iw = 0; if (sz_w) *sz_w = 0;
  return 0;
}
"""
_DEADLINE_FUNCTIONS: dict[tuple, tuple] = {}  # (nw, ng, np) -> (Function, its library's mpc_deadline_set)


def _deadline_callback(nw: int, ng: int, n_p: int) -> tuple[ca.Function, Any] | None:
    """(sqpmethod's iteration_callback for a problem of nw variables, ng rows and n_p parameters,
    the function of its library that sets the calling thread's deadline [s from now]), compiled
    and cached like the per-stage Functions; None (sqp_hpipm then ends by its iteration limits
    alone, and an overrun is reported after the call) without a C compiler."""
    key = (nw, ng, n_p)
    if key in _DEADLINE_FUNCTIONS:
        return _DEADLINE_FUNCTIONS[key]
    compiler = c_compiler()
    if compiler is None:
        _warn_no_compiler()
        return None
    name = f"mpc_deadline_{nw}_{ng}_{n_p}"
    source = (_DEADLINE_SOURCE.replace("NAME", name).replace("NW", str(nw)).replace("NG", str(ng))
              .replace("NP", str(n_p)))
    try:
        path = _compiled_library(name, source, compiler)
        fn = ca.external(name, path)
        setter = ctypes.CDLL(path).mpc_deadline_set  # the library CasADi loaded: one deadline per thread
        setter.argtypes, setter.restype = [ctypes.c_double], None
    except Exception as err:  # noqa: BLE001 (compiler error, unwritable cache)
        warnings.warn(f"compiling sqp_hpipm's deadline callback failed ({str(err).splitlines()[0][:200]}); "
                      "its solves end by their iteration limits alone")
        return None
    _DEADLINE_FUNCTIONS[key] = (fn, setter)
    return _DEADLINE_FUNCTIONS[key]


def _stage_function(name: str, inputs: list, outputs: list, jit: bool) -> ca.Function:
    """A per-stage Function; with jit, compiled C code from the disk cache (compiled on first
    use, see cache_dir) when a C compiler exists, else CasADi's VM with one warning per process."""
    fn = ca.Function(name, inputs, outputs, {"cse": True})  # common subexpressions eliminated once
    if not jit:
        return fn
    compiler = c_compiler()
    if compiler is None:
        _warn_no_compiler()
        return fn
    try:
        return _compiled_function(fn, compiler)
    except Exception as err:  # noqa: BLE001  (compiler error, unwritable cache: CasADi's virtual machine)
        warnings.warn(f"compiling {name} failed ({str(err).splitlines()[0][:200]}); using CasADi's VM")
        return fn
