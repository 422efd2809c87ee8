"""What the benchmark reports of the machine: CPU, BLAS kernels and threads, MKL, our per-edge kernels."""

from __future__ import annotations

import ctypes
import glob
import os
import platform
import subprocess


# --------------------------------------------------------------------------- machine / BLAS
def blas_report() -> dict:
    """Which BLAS kernels numpy and cvxopt's CHOLMOD run on, MKL's threads (PARDISO), and the variables in force."""
    report = {name: os.environ.get(name) for name in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE",
                                                       "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    try:
        import threadpoolctl

        report["numpy"] = [{k: info.get(k) for k in ("internal_api", "version", "architecture", "num_threads")}
                           for info in threadpoolctl.threadpool_info()]
    except ImportError:
        report["numpy"] = _openblas_of("numpy", "libscipy_openblas*", "scipy_openblas_get_corename64_",
                                       "scipy_openblas_get_num_threads64_")
    report["cvxopt"] = _openblas_of("cvxopt", "libopenblas*", "openblas_get_corename", "openblas_get_num_threads")
    report["MKL_NUM_THREADS"] = os.environ.get("MKL_NUM_THREADS")
    report["KMP_BLOCKTIME"] = os.environ.get("KMP_BLOCKTIME")
    from pgo_chordal.core.linear_solver import mkl_runtime

    mkl = mkl_runtime()
    report["mkl"] = None if mkl is None else {"max_threads": int(mkl.MKL_Get_Max_Threads())}
    return report


def _openblas_of(package: str, pattern: str, corename: str, num_threads: str) -> dict | None:
    """threadpoolctl is not installed: ask the wheel's bundled OpenBLAS itself (ctypes)."""
    try:
        module = __import__(package)
        if package == "cvxopt":
            import cvxopt.cholmod  # noqa: F401  (loads the bundled OpenBLAS)
        libs = sorted(glob.glob(os.path.join(os.path.dirname(module.__file__), "..", f"{package}.libs", pattern)))
        lib = ctypes.CDLL(libs[0])
        getattr(lib, corename).restype = ctypes.c_char_p
        return {"library": os.path.basename(libs[0]), "kernel": getattr(lib, corename)().decode(),
                "num_threads": int(getattr(lib, num_threads)())}
    except (ImportError, IndexError, OSError, AttributeError) as exc:
        return {"error": str(exc)}


def machine_report() -> dict:
    def command(*argv: str) -> str:
        try:
            return subprocess.run(argv, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    lscpu = command("lscpu")
    keep = ("Model name", "CPU(s)", "Thread(s) per core", "L2 cache", "L3 cache", "Hypervisor vendor")
    lines = [" ".join(line.split()) for line in lscpu.splitlines() if line.split(":")[0].strip() in keep]
    versions = {}
    for name in ("numpy", "scipy", "mkl", "cvxopt", "pymetis", "g2opy", "gtsam"):
        try:
            from importlib.metadata import version

            versions[name] = version(name)
        except Exception:  # a missing package is just not reported
            versions[name] = None
    from pgo_chordal.core import accel as per_edge
    from pgo_chordal.core.linear_solver import mkl_runtime

    mkl = mkl_runtime()
    threads = (f"two threads from {per_edge.PARALLEL_FROM_EDGES} edges (MKL's OpenMP runtime)"
               if mkl is not None and per_edge.share_openmp_runtime(mkl) and mkl.MKL_Get_Max_Threads() >= 2
               else "one thread")
    return {"nproc": command("nproc"), "lscpu": lines, "python": platform.python_version(),
            "load_average": os.getloadavg(), "versions": versions, "kernels": f"{per_edge.ACTIVE}, {threads}"}
