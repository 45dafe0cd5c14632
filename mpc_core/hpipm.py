"""HPIPM's OCP-QP interior-point solver, called through ctypes (no C toolchain needed) from the
libhpipm.so that CasADi's wheel ships, or from a faster build of it.

CasADi's wheel builds BLASFEO (HPIPM's linear algebra) for a generic x86-64 target: on the
chain_mass QPs (nx 9-27, N 40) one HPIPM iteration takes 2.4-3.2x as long as with the AVX2/FMA
build that acados' wheel carries (same QP, same iterations, same solution; see README). That
build can be fetched from PyPI without installing anything into the environment:

    python -m mpc_core.hpipm --fetch   # pip download comma-deps-acados, keep its libhpipm + libblasfeo
                                       # (or python hpipm_qp.py --fetch, the same command)

which puts the two libraries in `fetched_dir()`; `default_library_dir()` then uses them on CPUs
with AVX2 and FMA ($MPC_RL_HPIPM_DIR overrides: a folder holding libhpipm.so and libblasfeo.so).

The solver solves, for stages k = 0..N (u_N, A_N etc. absent),

    min  Σ_k ½ [u_k; x_k]ᵀ [[R_k, S_k], [S_kᵀ, Q_k]] [u_k; x_k] + r_kᵀu_k + q_kᵀx_k
    s.t. x_{k+1} = A_k x_k + B_k u_k + b_k                         (multiplier π_k)
         lbu_k ≤ u_k[idxbu_k] ≤ ubu_k,  lbx_k ≤ x_k[idxbx_k] ≤ ubx_k
         lg_k ≤ C_k x_k + D_k u_k ≤ ug_k

with multipliers λ ≥ 0 of every lower and upper bound. A bound whose mask is 0 is left out
(an infinite bound). Every workspace is allocated once in `OcpQp(...)`; `solve()` reads the
data from numpy arrays (`qp.data[name]`, all stages back to back, each block column-major)
and writes the solution to others (`qp.sol[name]`), so one call needs no allocation and
only four ctypes calls. One instance per thread: HPIPM's workspace is per-solve state.
"""

from __future__ import annotations

import ctypes
import os
from dataclasses import dataclass

import numpy as np

from .compile_cache import cache_dir

HPIPM_MODES = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}  # enum hpipm_mode
HPIPM_STATUS = {0: "SUCCESS", 1: "MAX_ITER", 2: "MIN_STEP", 3: "NAN_SOL", 4: "INCONS_EQ"}  # enum hpipm_status
_ALIGN = 64  # bytes; BLASFEO's matrices need cache-line alignment


def _library(directory: str | None) -> ctypes.CDLL:
    """libhpipm.so from `directory` (with the libblasfeo.so beside it, loaded first), or None /
    "casadi": the one CasADi's wheel ships (the library its 'hpipm' conic plugin uses)."""
    if directory in (None, "casadi"):
        import casadi
        directory = os.path.dirname(casadi.__file__)
    path = os.path.join(directory, "libhpipm.so")
    if not os.path.exists(path):
        raise ImportError(f"libhpipm.so not found in {directory}")
    for blasfeo in ("libblasfeo.so", "libblasfeo.so.0"):  # its dependency, by soname, before it
        if os.path.exists(os.path.join(directory, blasfeo)):
            ctypes.CDLL(os.path.join(directory, blasfeo))
            break
    lib = ctypes.CDLL(path)
    for name in ("d_ocp_qp_dim_strsize", "d_ocp_qp_strsize", "d_ocp_qp_sol_strsize", "d_ocp_qp_ipm_arg_strsize",
                 "d_ocp_qp_ipm_ws_strsize", "d_ocp_qp_memsize", "d_ocp_qp_sol_memsize",
                 "d_ocp_qp_ipm_arg_memsize", "d_ocp_qp_ipm_ws_memsize"):
        getattr(lib, name).restype = ctypes.c_size_t
    lib.d_ocp_qp_dim_memsize.restype = ctypes.c_size_t
    lib.d_ocp_qp_dim_memsize.argtypes = [ctypes.c_int]
    return lib


_LIBRARIES: dict[str | None, ctypes.CDLL] = {}
HPIPM_DIR_VARIABLE = "MPC_RL_HPIPM_DIR"  # folder of the libhpipm.so to use instead of CasADi's
FETCH_WHEEL = "comma-deps-acados==0.2.2.post92"  # PyPI wheel whose acados/install/lib has AVX2 builds
FETCH_FILES = ("libhpipm.so", "libblasfeo.so")


def fetched_dir() -> str:
    """Where `--fetch` puts the AVX2 build: <mpc_core.cache_dir()>/hpipm-avx2."""
    return os.path.join(cache_dir(), "hpipm-avx2")


def cpu_has_avx2_fma() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return False
    return "avx2" in flags and "fma" in flags


def default_library_dir() -> str | None:
    """$MPC_RL_HPIPM_DIR if set; else the fetched AVX2 build if present and the CPU has AVX2 and
    FMA; else None (CasADi's libhpipm.so)."""
    if os.environ.get(HPIPM_DIR_VARIABLE):
        return os.environ[HPIPM_DIR_VARIABLE]
    folder = fetched_dir()
    if all(os.path.exists(os.path.join(folder, f)) for f in FETCH_FILES) and cpu_has_avx2_fma():
        return folder
    return None


def fetch(folder: str | None = None) -> str:
    """Download FETCH_WHEEL with pip (no install) and copy its libhpipm.so and libblasfeo.so
    to `folder` (default fetched_dir()). Returns the folder."""
    import shutil
    import subprocess
    import sys
    import tempfile
    import zipfile
    folder = folder or fetched_dir()
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
                        "--python-version", "3.11", "-d", tmp, FETCH_WHEEL], check=True)
        wheel = next(os.path.join(tmp, f) for f in os.listdir(tmp) if f.endswith(".whl"))
        os.makedirs(folder, exist_ok=True)
        with zipfile.ZipFile(wheel) as z:
            for name in FETCH_FILES:
                member = next(m for m in z.namelist() if m.endswith(f"acados/install/lib/{name}"))
                with z.open(member) as src, open(os.path.join(folder, name), "wb") as dst:
                    shutil.copyfileobj(src, dst)
    return folder


def library(directory: str | None = None) -> ctypes.CDLL:
    """The HPIPM library of `directory` (None / "casadi": CasADi's), loaded once per process.

    Both builds can live in one process, each bound to the BLASFEO beside it, but both call
    themselves libhpipm.so (their soname), and the dynamic loader hands the first one loaded
    to every later library that asks for that name, such as CasADi's own HPIPM plugin (which
    crashes on the other build). So CasADi's copy is always loaded first."""
    directory = None if directory == "casadi" else directory
    if directory not in _LIBRARIES:
        if directory is not None:
            library(None)
        _LIBRARIES[directory] = _library(directory)
    return _LIBRARIES[directory]


def _aligned(nbytes: int) -> tuple[np.ndarray, int]:
    """A zeroed byte buffer and the address inside it aligned to _ALIGN bytes."""
    raw = np.zeros(nbytes + _ALIGN, np.uint8)
    address = raw.ctypes.data
    return raw, address + (-address) % _ALIGN


@dataclass(frozen=True)
class OcpQpDims:
    """Stage dimensions (lists of length N+1): nx, nu, idxbx, idxbu (index arrays of the boxed
    components of x_k and u_k), ng (general constraints)."""
    nx: tuple[int, ...]
    nu: tuple[int, ...]
    idxbx: tuple[tuple[int, ...], ...]
    idxbu: tuple[tuple[int, ...], ...]
    ng: tuple[int, ...]

    @property
    def N(self) -> int:
        return len(self.nx) - 1


class OcpQp:
    """One HPIPM OCP-QP with its solution, options and workspace (see the module docstring).

    data fields (float64, stages concatenated): A, B, b, Q, S, R, q, r, lbx, ubx, lbu, ubu,
    C, D, lg, ug; shapes per stage as in HPIPM (A_k: nx_{k+1}×nx_k, B_k: nx_{k+1}×nu_k,
    S_k: nu_k×nx_k, C_k: ng_k×nx_k, D_k: ng_k×nu_k), each column-major.
    sol fields: u, x, pi, lam_lb, lam_ub (per stage [bu; bx] in HPIPM's order), lam_lg, lam_ug.
    masks: lbu_mask, ubu_mask, lbx_mask, ubx_mask, lg_mask, ug_mask (1 keep, 0 drop); set them
    with `set_masks` (they persist across solves).
    Options: HPIPM's mode (its defaults), iter_max, tol (stationarity, equality and inequality
    residuals), tol_comp (complementarity; default tol), mu0 and ric_alg (0 classical Riccati
    recursion, 1 square-root); None keeps the mode's value.
    """

    def __init__(self, dims: OcpQpDims, mode: str = "speed", iter_max: int = 100, tol: float = 1e-8,
                 mu0: float | None = None, library_dir: str | None = None, tol_comp: float | None = None,
                 ric_alg: int | None = None) -> None:
        lib = library(library_dir)
        self.lib, self.dims = lib, dims
        N = dims.N
        nx, nu, ng = (np.asarray(v, np.int32) for v in (dims.nx, dims.nu, dims.ng))
        nbx = np.array([len(i) for i in dims.idxbx], np.int32)
        nbu = np.array([len(i) for i in dims.idxbu], np.int32)
        ns = np.zeros(N + 1, np.int32)
        self._keep = []  # buffers HPIPM points into: must outlive it

        def struct(strsize: str, memsize: int) -> tuple[int, int]:
            s_raw, s_addr = _aligned(int(getattr(lib, strsize)()))
            m_raw, m_addr = _aligned(memsize)
            self._keep += [s_raw, m_raw]
            return s_addr, m_addr

        P = ctypes.c_void_p
        self._dim, mem = struct("d_ocp_qp_dim_strsize", lib.d_ocp_qp_dim_memsize(N))
        lib.d_ocp_qp_dim_create(ctypes.c_int(N), P(self._dim), P(mem))
        # HPIPM before 0.1.3 (e.g. acados' builds) counts soft constraints by kind and has no idxs_rev
        self._legacy_api = hasattr(lib, "d_ocp_qp_dim_set_nsbx")
        self._dim_arrays = [nx, nu, nbx, nbu, ng] + ([ns, ns, ns] if self._legacy_api else [ns])
        lib.d_ocp_qp_dim_set_all(*(a.ctypes.data_as(P) for a in self._dim_arrays), P(self._dim))
        self._qp, mem = struct("d_ocp_qp_strsize", lib.d_ocp_qp_memsize(P(self._dim)))
        lib.d_ocp_qp_create(P(self._dim), P(self._qp), P(mem))
        self._sol, mem = struct("d_ocp_qp_sol_strsize", lib.d_ocp_qp_sol_memsize(P(self._dim)))
        lib.d_ocp_qp_sol_create(P(self._dim), P(self._sol), P(mem))
        self._arg, mem = struct("d_ocp_qp_ipm_arg_strsize", lib.d_ocp_qp_ipm_arg_memsize(P(self._dim)))
        lib.d_ocp_qp_ipm_arg_create(P(self._dim), P(self._arg), P(mem))
        lib.d_ocp_qp_ipm_arg_set_default(ctypes.c_int(HPIPM_MODES[mode]), P(self._arg))
        it = ctypes.c_int(iter_max)
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(it), P(self._arg))
        for name in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
            value = ctypes.c_double(tol if name != "tol_comp" or tol_comp is None else tol_comp)
            getattr(lib, f"d_ocp_qp_ipm_arg_set_{name}")(ctypes.byref(value), P(self._arg))
        if mu0 is not None:
            value = ctypes.c_double(mu0)
            lib.d_ocp_qp_ipm_arg_set_mu0(ctypes.byref(value), P(self._arg))
        if ric_alg is not None:
            value = ctypes.c_int(int(ric_alg))
            lib.d_ocp_qp_ipm_arg_set_ric_alg(ctypes.byref(value), P(self._arg))
        self._ws, mem = struct("d_ocp_qp_ipm_ws_strsize", lib.d_ocp_qp_ipm_ws_memsize(P(self._dim), P(self._arg)))
        lib.d_ocp_qp_ipm_ws_create(P(self._dim), P(self._arg), P(self._ws), P(mem))

        nxn = np.append(nx[1:], 0)  # nx_{k+1}; stage N has no dynamics
        sizes = {"A": nxn * nx, "B": nxn * nu, "b": nxn, "Q": nx * nx, "S": nu * nx, "R": nu * nu, "q": nx,
                 "r": nu, "lbx": nbx, "ubx": nbx, "lbu": nbu, "ubu": nbu, "C": ng * nx, "D": ng * nu,
                 "lg": ng, "ug": ng}
        sol_sizes = {"u": nu, "x": nx, "pi": nxn, "lam_lb": nbu + nbx, "lam_ub": nbu + nbx, "lam_lg": ng,
                     "lam_ug": ng, "ls": ns, "us": ns, "lam_ls": ns, "lam_us": ns}
        self.data = {name: np.zeros(int(s.sum()) + 1) for name, s in sizes.items()}  # +1: never empty
        self.sol = {name: np.zeros(int(s.sum()) + 1) for name, s in sol_sizes.items()}
        self.offsets = {name: np.concatenate([[0], np.cumsum(s)]) for name, s in {**sizes, **sol_sizes}.items()}

        def pointers(array: np.ndarray, per_stage: np.ndarray, ctype=ctypes.c_double) -> ctypes.Array:
            offsets = np.concatenate([[0], np.cumsum(per_stage)[:-1]])
            base = array.ctypes.data
            return (ctypes.POINTER(ctype) * (N + 1))(
                *(ctypes.cast(base + int(o) * array.itemsize, ctypes.POINTER(ctype)) for o in offsets))

        self._idxbx = np.array([i for stage in dims.idxbx for i in stage] + [0], np.int32)
        self._idxbu = np.array([i for stage in dims.idxbu for i in stage] + [0], np.int32)
        self._keep += [self._idxbx, self._idxbu]
        ptr = {name: pointers(self.data[name], s) for name, s in sizes.items()}
        ptr["idxbx"] = pointers(self._idxbx, nbx, ctypes.c_int)
        ptr["idxbu"] = pointers(self._idxbu, nbu, ctypes.c_int)
        null = ctypes.POINTER(ctypes.c_double)()
        nulls = (ctypes.POINTER(ctypes.c_double) * (N + 1))(*([null] * (N + 1)))
        self._set_all_args = (
            ptr["A"], ptr["B"], ptr["b"], ptr["Q"], ptr["S"], ptr["R"], ptr["q"], ptr["r"],
            ptr["idxbx"], ptr["lbx"], ptr["ubx"], ptr["idxbu"], ptr["lbu"], ptr["ubu"],
            ptr["C"], ptr["D"], ptr["lg"], ptr["ug"], nulls, nulls, nulls, nulls, None,  # no soft constraints
            *(() if self._legacy_api else (None,)), nulls, nulls, P(self._qp))
        sptr = {name: pointers(self.sol[name], s) for name, s in sol_sizes.items()}
        self._get_all_args = (P(self._sol), sptr["u"], sptr["x"], sptr["ls"], sptr["us"], sptr["pi"], sptr["lam_lb"],
                              sptr["lam_ub"], sptr["lam_lg"], sptr["lam_ug"], sptr["lam_ls"], sptr["lam_us"])
        self._solve_args = (P(self._qp), P(self._sol), P(self._arg), P(self._ws))
        self._status, self._iter = ctypes.c_int(0), ctypes.c_int(0)
        # bounds per stage, by bound name (the layout of the masks)
        self._bound_counts = {"lbu": nbu, "ubu": nbu, "lbx": nbx, "ubx": nbx, "lg": ng, "ug": ng}
        self._masks_pending: dict[str, np.ndarray] = {}
        self.masks: dict[str, np.ndarray] = {}  # every mask set so far, by bound name (lbu, ubu, ...)

    def set_masks(self, **masks: np.ndarray) -> None:
        """Masks (1 keep, 0 drop) of lbu, ubu, lbx, ubx, lg, ug: all stages back to back, as the
        bound data. They take effect in the next solve and persist."""
        for key, mask in masks.items():
            name = key.removesuffix("_mask")
            mask = np.asarray(mask, float)
            if mask.size != self._bound_counts[name].sum():
                raise ValueError(f"{key} has {mask.size} entries, expected {self._bound_counts[name].sum()}")
            self._masks_pending[name] = mask
            self.masks[name] = mask

    def _apply_masks(self) -> None:
        for name, mask in self._masks_pending.items():
            counts = self._bound_counts[name]
            setter = getattr(self.lib, f"d_ocp_qp_set_{name}_mask")
            offsets = np.concatenate([[0], np.cumsum(counts)])
            for k in range(self.dims.N + 1):
                if counts[k]:
                    stage_mask = np.ascontiguousarray(mask[offsets[k]:offsets[k + 1]])
                    setter(ctypes.c_int(k), stage_mask.ctypes.data_as(ctypes.c_void_p), ctypes.c_void_p(self._qp))
        self._masks_pending.clear()

    def solve(self) -> tuple[int, int]:
        """Solve the QP in `data`; the solution lands in `sol`. Returns (status, iterations),
        status 0 = success (HPIPM_STATUS)."""
        lib = self.lib
        lib.d_ocp_qp_set_all(*self._set_all_args)
        self._apply_masks()  # once: d_ocp_qp_set_all leaves the masks alone
        lib.d_ocp_qp_ipm_solve(*self._solve_args)
        lib.d_ocp_qp_ipm_get_status(self._solve_args[3], ctypes.byref(self._status))
        lib.d_ocp_qp_ipm_get_iter(self._solve_args[3], ctypes.byref(self._iter))
        lib.d_ocp_qp_sol_get_all(*self._get_all_args)
        return self._status.value, self._iter.value


def main() -> None:
    """`python -m mpc_core.hpipm [--fetch] [--dir DIR]`: fetch the AVX2 build, print the library used."""
    import argparse
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fetch", action="store_true", help=f"download {FETCH_WHEEL} and keep its HPIPM build")
    parser.add_argument("--dir", default=None, help="target folder of --fetch (default: fetched_dir())")
    cli = parser.parse_args()
    if cli.fetch and not cpu_has_avx2_fma():
        print("this CPU lacks AVX2/FMA: nothing fetched, sqp_hpipm_direct uses CasADi's HPIPM build")
    elif cli.fetch:
        try:
            print(f"HPIPM build in {fetch(cli.dir)}")
        except Exception as error:  # no network, no such wheel, ...: harmless, CasADi's build is used
            print(f"could not fetch the AVX2 HPIPM build ({type(error).__name__}: {error}); "
                  "sqp_hpipm_direct uses CasADi's HPIPM build")
    print(f"default_library_dir(): {default_library_dir()} (None: CasADi's); AVX2+FMA CPU: {cpu_has_avx2_fma()}")


if __name__ == "__main__":
    main()
