"""Builds and loads the fused CPU kernels of ``sureflow_rl/ops/csrc``: the Mamba selective scan
(``selective_scan_cpu.cpp``) and the depthwise causal conv1d (``causal_conv1d_cpu.cpp``).

The kernels are dependency-free C++ files (no torch headers), compiled with the system C++
compiler on first use into a per-machine cache (one shared library) and called through
:mod:`ctypes` with the tensors' data pointers. They parallelize with OpenMP: loaded into a process
that already imported torch, the library's ``libgomp.so.1`` resolves to torch's, so they share
torch's thread pool and follow ``torch.set_num_threads``. Why not ``torch.utils.cpp_extension``:
including the torch headers makes one build take about a minute on a 2-core machine (and needs
ninja), against ~2 s here; and building at ``pip install`` time would need torch inside pip's
isolated build environment (a multi-GB CUDA download). ctypes releases the GIL during the
call, and the kernel runs its own threads.

The compiler flags depend on the machine and the compiler (:func:`compile_flags`). The cache key
covers the sources, the compiler's version line, the flags and the CPU's feature flags (the build
targets the host CPU), so a cache shared between machines never loads a binary built for another
CPU. Builds are atomic (compile to a temporary name, then rename).

Environment variables:
    ``SUREFLOW_KERNEL_BACKEND``: ``auto`` (default: the fused kernels when they build, else the
        PyTorch implementations with a logged warning), ``fused`` (fail if they cannot be built)
        or ``torch`` (never build them).
    ``SUREFLOW_CACHE_DIR``: cache root (default ``$XDG_CACHE_HOME/sureflow_rl`` or
        ``~/.cache/sureflow_rl``).
    ``CXX``: the C++ compiler (default ``c++``, then ``g++``, ``clang++``).
    ``SUREFLOW_CXXFLAGS``: extra compiler flags, appended (part of the cache key); e.g.
        ``-mno-avx512f`` builds the generic vector code on x86-64, ``-DSUREFLOW_PORTABLE`` also
        leaves out every x86 intrinsic and ``-fno-openmp`` builds without OpenMP (what other
        machines and compilers get).
"""
from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch

from sureflow_rl._cache_root import cache_root

__all__ = [
    "KERNEL_VARIANTS",
    "buildable_variants",
    "cpu_kernels_available",
    "kernel_info",
    "load_kernel_variant",
    "use_kernels",
    "kernel_backend",
    "load_cpu_kernels",
    "compile_flags",
    "compiler_id",
    "CPUKernelsUnavailable",
    "ScanArgs",
    "ConvArgs",
    "Strides",
]

logger = logging.getLogger(__name__)

CSRC = Path(__file__).resolve().parent / "csrc"
_SOURCES = ("selective_scan_cpu.cpp", "causal_conv1d_cpu.cpp")
_HEADERS = ("cpu_simd.h",)
_ABI_VERSION = 6
_BACKENDS = ("auto", "fused", "torch")
# Homebrew's libomp (Apple clang ships no OpenMP runtime): Apple silicon, then Intel prefix
_LIBOMP_PREFIXES = ("/opt/homebrew/opt/libomp", "/usr/local/opt/libomp")


class CPUKernelsUnavailable(RuntimeError):
    """The fused CPU kernels could not be built or loaded (the message says why)."""


class Strides(ctypes.Structure):
    """Element strides of a ``[B, D, L]`` tensor."""

    _fields_ = [("b", ctypes.c_int64), ("d", ctypes.c_int64), ("l", ctypes.c_int64)]


class ScanArgs(ctypes.Structure):
    """Mirror of ``ScanArgs`` in ``selective_scan_cpu.cpp`` (keep in sync with ``_ABI_VERSION``)."""

    _fields_ = [
        (name, ctypes.c_int64)
        for name in ("batch", "dim", "seqlen", "dstate", "groups", "nthreads", "softplus")
    ] + [
        ("u", ctypes.c_void_p), ("su", Strides),
        ("delta", ctypes.c_void_p), ("sdt", Strides),
        ("delta_bias", ctypes.c_void_p),
        ("z", ctypes.c_void_p), ("sz", Strides),
        ("A_t", ctypes.c_void_p), ("Bm", ctypes.c_void_p), ("Cm", ctypes.c_void_p),
        ("Dv", ctypes.c_void_p),
        ("out", ctypes.c_void_p), ("so", Strides),
        ("last_state", ctypes.c_void_p),
        ("y_pre", ctypes.c_void_p), ("syp", Strides),
        ("dout", ctypes.c_void_p), ("sdo", Strides),
        ("dlast", ctypes.c_void_p),
        ("du", ctypes.c_void_p), ("sdu", Strides),
        ("ddelta", ctypes.c_void_p), ("sddt", Strides),
        ("dz", ctypes.c_void_p), ("sdz", Strides),
        ("dA_t", ctypes.c_void_p), ("dB", ctypes.c_void_p), ("dC", ctypes.c_void_p),
        ("dD", ctypes.c_void_p), ("ddelta_bias", ctypes.c_void_p),
        ("dt_low", ctypes.c_void_p), ("sdlb", ctypes.c_int64), ("sdll", ctypes.c_int64),
        ("dt_rank", ctypes.c_int64), ("dt_wt", ctypes.c_void_p),
        ("d_dt_low", ctypes.c_void_p), ("d_dt_wt", ctypes.c_void_p),
    ]


class ConvArgs(ctypes.Structure):
    """Mirror of ``ConvArgs`` in ``causal_conv1d_cpu.cpp``."""

    _fields_ = [
        (name, ctypes.c_int64)
        for name in ("batch", "dim", "seqlen", "width", "silu", "nthreads")
    ] + [
        ("x", ctypes.c_void_p), ("sxb", ctypes.c_int64), ("sxl", ctypes.c_int64),
        ("w", ctypes.c_void_p), ("bias", ctypes.c_void_p), ("out", ctypes.c_void_p),
        ("dout", ctypes.c_void_p), ("sdb", ctypes.c_int64), ("sdl", ctypes.c_int64),
        ("dout2", ctypes.c_void_p), ("sd2b", ctypes.c_int64), ("sd2l", ctypes.c_int64),
        ("dx", ctypes.c_void_p), ("dw", ctypes.c_void_p), ("dbias", ctypes.c_void_p),
    ]


def kernel_backend() -> str:
    """The requested CPU kernel backend (``SUREFLOW_KERNEL_BACKEND``), validated.

    Examples:
        >>> kernel_backend() in ("auto", "fused", "torch")
        True
    """
    value = os.environ.get("SUREFLOW_KERNEL_BACKEND", "auto").strip().lower()
    if value not in _BACKENDS:
        raise ValueError(f"SUREFLOW_KERNEL_BACKEND must be one of {_BACKENDS}, got {value!r}")
    return value


def compiler_id(version_text: str) -> str:
    """The compiler family from its ``--version`` output: ``"apple-clang"``, ``"clang"``,
    ``"gcc"`` or ``"unknown"``.

    Examples:
        >>> compiler_id("Apple clang version 15.0.0 (clang-1500.3.9.4)")
        'apple-clang'
        >>> compiler_id("g++ (Debian 12.2.0-14) 12.2.0")
        'gcc'
    """
    text = version_text.lower()
    if "apple clang" in text or "apple llvm" in text:
        return "apple-clang"
    if "clang" in text:
        return "clang"
    if "g++" in text or "gcc" in text or "free software foundation" in text:
        return "gcc"
    return "unknown"


def compile_flags(machine: str, compiler: str, libomp: str | None = None) -> list[str]:
    """Compiler flags of the kernel build for a machine (``platform.machine()``) and a compiler
    family (:func:`compiler_id`).

    * x86-64 (GCC, clang, unknown): ``-march=native -mprefer-vector-width=512`` (AVX-512 where the
      CPU has it: the kernels' vectors are 64 bytes) and ``-fopenmp``.
    * AArch64 (GCC, clang): ``-mcpu=native`` and ``-fopenmp``; the portable vector path (the x86
      flags do not exist there).
    * Apple clang: no ``-fopenmp`` (Apple ships no OpenMP runtime); with Homebrew's libomp at
      ``libomp`` (a prefix), ``-Xpreprocessor -fopenmp`` and ``-lomp``, else a build without
      OpenMP (single-threaded kernels). No CPU flag on Apple silicon (its default target is the
      host family); x86-64 Macs get the x86 flags.
    * Other machines: no CPU flag (the compiler's default target), ``-fopenmp``.

    Args:
        machine: ``platform.machine()`` (``x86_64``, ``AMD64``, ``aarch64``, ``arm64``, ...).
        compiler: ``"gcc"``, ``"clang"``, ``"apple-clang"`` or ``"unknown"``.
        libomp: Homebrew libomp prefix (only used for Apple clang).

    Examples:
        >>> compile_flags("aarch64", "gcc")[:2]
        ['-O3', '-mcpu=native']
        >>> "-fopenmp" in compile_flags("arm64", "apple-clang")
        False
    """
    machine = machine.lower()
    if machine in ("x86_64", "amd64", "x64"):
        target = ["-march=native", "-mprefer-vector-width=512"]
    elif machine in ("aarch64", "arm64") and compiler != "apple-clang":
        target = ["-mcpu=native"]
    else:
        target = []
    if compiler != "apple-clang":
        openmp, link = ["-fopenmp"], []
    elif libomp:
        openmp = ["-Xpreprocessor", "-fopenmp", f"-I{libomp}/include"]
        link = [f"-L{libomp}/lib", "-lomp"]
    else:
        openmp, link = [], []
    return ["-O3", *target, "-funroll-loops", "-std=c++17", "-shared", "-fPIC", *openmp,
            "-fno-math-errno", *link]


def _compiler() -> str:
    candidates = [os.environ["CXX"]] if os.environ.get("CXX") else ["c++", "g++", "clang++"]
    for cxx in candidates:
        path = shutil.which(cxx)
        if path:
            return path
    raise CPUKernelsUnavailable(
        f"no C++ compiler found (tried {candidates}); install g++ or set CXX, or set "
        "SUREFLOW_KERNEL_BACKEND=torch"
    )


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _libomp() -> str | None:
    return next((p for p in _LIBOMP_PREFIXES if os.path.isfile(f"{p}/include/omp.h")), None)


def _flags(version: str) -> list[str]:
    compiler = compiler_id(version)
    libomp = _libomp() if compiler == "apple-clang" else None
    flags = compile_flags(platform.machine(), compiler, libomp)
    return [*flags, *os.environ.get("SUREFLOW_CXXFLAGS", "").split()]


def _first_errors(stderr: str, count: int = 12) -> str:
    """The first ``count`` lines of a compiler's output from its first error on."""
    lines = stderr.splitlines()
    start = next((i for i, line in enumerate(lines) if "error" in line.lower()), 0)
    return "\n".join(lines[start:start + count])


def _build(cxx: str, extra_flags: Sequence[str] = (), sources: Path = CSRC) -> Path:
    """Builds (or finds in the cache) the library from ``sources`` with the machine's flags,
    ``SUREFLOW_CXXFLAGS`` and ``extra_flags``; returns its path."""
    files = [sources / name for name in (*_SOURCES, *_HEADERS)]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise CPUKernelsUnavailable(f"kernel sources {missing} are missing from the installation")
    proc = subprocess.run([cxx, "--version"], capture_output=True, text=True, check=False)
    version = "".join(proc.stdout.splitlines()[:1])
    flags = [*_flags(proc.stdout), *extra_flags]
    key = hashlib.sha256(
        b"\0".join(
            [f.read_bytes() for f in files]
            + [" ".join(flags).encode(), version.encode(), _cpu_flags().encode(),
               platform.machine().encode()]
        )
    ).hexdigest()[:16]
    out_dir = cache_root() / "cpu_kernels"
    lib = out_dir / f"sureflow_cpu_kernels_{key}.so"
    if lib.is_file():
        return lib
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=lib.stem + ".", suffix=".tmp.so", dir=out_dir)
    os.close(fd)
    cmd = [cxx, *flags, *(str(sources / name) for name in _SOURCES), "-o", tmp]
    logger.info("building the fused CPU kernels: %s", " ".join(cmd))
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        os.unlink(tmp)
        raise CPUKernelsUnavailable(
            f"compiling {list(_SOURCES)} in {sources} failed (exit {proc.returncode})\n"
            f"compiler: {cxx} ({version or 'no version line'}; {platform.machine()})\n"
            f"flags: {' '.join(flags)}\n"
            f"first error lines:\n{_first_errors(proc.stderr + proc.stdout)}"
        )
    os.replace(tmp, lib)  # atomic: concurrent builders each install a complete file
    return lib


def _load(path: Path) -> ctypes.CDLL:
    """Loads a built library, checks its ABI and types its entry points."""
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as err:  # dlopen failure of a built file
        raise CPUKernelsUnavailable(f"loading the fused kernel library failed: {err}") from err
    lib.sureflow_scan_abi_version.restype = ctypes.c_int64
    if lib.sureflow_scan_abi_version() != _ABI_VERSION:
        raise CPUKernelsUnavailable(
            f"{path} has ABI {lib.sureflow_scan_abi_version()}, expected {_ABI_VERSION}"
        )
    for name, struct in (
        ("sureflow_scan_fwd", ScanArgs), ("sureflow_scan_bwd", ScanArgs),
        ("sureflow_conv_fwd", ConvArgs), ("sureflow_conv_bwd", ConvArgs),
    ):
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int64
        fn.argtypes = [ctypes.POINTER(struct), ctypes.c_int64]
    return lib


_LOCK = threading.Lock()
_LIB: ctypes.CDLL | None = None
# Why the kernels are unavailable, remembered for the process as a message, not as the exception:
# re-raising one stored exception object appends every raise's frames to its ``__traceback__``,
# and those frames keep each caller's locals (its tensors) alive, so memory grew with every call.
_ERROR: str | None = None
# the library :func:`use_kernels` routes every call to (None: the default build)
_OVERRIDE: ctypes.CDLL | None = None
_VARIANT_LIBS: dict[tuple[str, str], ctypes.CDLL] = {}


def load_cpu_kernels() -> ctypes.CDLL:
    """Builds (once per machine) and loads the fused CPU kernel library (scan and conv).

    Returns:
        The loaded library, with ``sureflow_scan_{fwd,bwd}`` / ``sureflow_conv_{fwd,bwd}`` typed.

    Raises:
        CPUKernelsUnavailable: no compiler, a failed build, or an ABI mismatch (the reason is in
            the message; the failure is remembered for the process).

    Examples:
        >>> lib = load_cpu_kernels()
        >>> lib.sureflow_scan_abi_version() == _ABI_VERSION
        True
    """
    global _LIB, _ERROR
    if _OVERRIDE is not None:
        return _OVERRIDE
    if _LIB is not None:
        return _LIB
    if _ERROR is not None:
        raise CPUKernelsUnavailable(_ERROR)  # a fresh exception: see _ERROR
    with _LOCK:
        if _LIB is not None:
            return _LIB
        if _ERROR is not None:
            raise CPUKernelsUnavailable(_ERROR)
        try:
            lib = _load(_build(_compiler()))
        except CPUKernelsUnavailable as err:
            _ERROR = str(err)
            raise
        _LIB = lib
        return lib


# The ISA classes of the kernels (cpu_simd.h says what each is). The default build is the best
# class the machine has: -march=native decides.
KERNEL_VARIANTS = ("avx512", "avx2", "portable")


def _variant_flags(variant: str) -> tuple[str, ...]:
    """Flags added to the default build's for a variant; none for the one the default build is,
    so that both share one cached library."""
    if variant == "avx2" and "avx512f" in _cpu_flags().split():
        return ("-mno-avx512f",)
    if variant == "portable":
        return ("-DSUREFLOW_PORTABLE",)
    return ()


def buildable_variants(cpu_flags: str | None = None, machine: str | None = None) -> list[str]:
    """The kernel variants (:data:`KERNEL_VARIANTS`) this machine can build and run.

    ``avx512`` needs AVX-512 F and DQ, ``avx2`` AVX2 and FMA (both x86-64 only); ``portable`` (no
    intrinsics) builds everywhere.

    Args:
        cpu_flags: the CPU's feature flags (default: this machine's ``/proc/cpuinfo``).
        machine: ``platform.machine()`` (default: this machine's).

    Examples:
        >>> buildable_variants("fpu sse2 avx2 fma", "x86_64")
        ['avx2', 'portable']
        >>> buildable_variants("fp asimd", "aarch64")
        ['portable']
    """
    flags = set((_cpu_flags() if cpu_flags is None else cpu_flags).split())
    machine = (platform.machine() if machine is None else machine).lower()
    out = []
    if machine in ("x86_64", "amd64", "x64"):
        if {"avx512f", "avx512dq"} <= flags:
            out.append("avx512")
        if {"avx2", "fma"} <= flags:
            out.append("avx2")
    return [*out, "portable"]


def load_kernel_variant(variant: str, sources: str | os.PathLike | None = None) -> ctypes.CDLL:
    """Builds (once per machine, cached like the default build) and loads one kernel variant.

    For benchmarks and tests, which run every variant in one process: the library is routed to
    by :func:`use_kernels`; the default build (:func:`load_cpu_kernels`) is left alone.

    Args:
        variant: one of :func:`buildable_variants`.
        sources: a directory with the kernel sources (default: the installed ``csrc``), e.g. an
            older revision's, to time it beside this one.

    Raises:
        ValueError: an unknown variant, or one this CPU cannot run.
        CPUKernelsUnavailable: the build failed (the message names the compiler and the error).
    """
    if variant not in KERNEL_VARIANTS:
        raise ValueError(f"unknown kernel variant {variant!r}; expected one of {KERNEL_VARIANTS}")
    if variant not in buildable_variants():
        raise ValueError(
            f"kernel variant {variant!r} needs CPU features this machine lacks "
            f"(it can build {buildable_variants()})"
        )
    src = Path(sources) if sources is not None else CSRC
    key = (variant, str(src.resolve()))
    with _LOCK:
        if key not in _VARIANT_LIBS:
            _VARIANT_LIBS[key] = _load(_build(_compiler(), _variant_flags(variant), src))
        return _VARIANT_LIBS[key]


def kernel_info(lib: ctypes.CDLL | None = None) -> dict:
    """What a kernel library is: ``isa`` (``avx512``, ``avx2`` or ``portable``), ``vec_bytes``
    (the bytes of one vector: 16 float lanes per 64) and ``state_block`` (state entries per
    block); ``None`` for each where the library predates the query (an older revision's).

    Args:
        lib: a loaded library (default: :func:`load_cpu_kernels`).

    Examples:
        >>> kernel_info()["isa"] in KERNEL_VARIANTS
        True
    """
    lib = load_cpu_kernels() if lib is None else lib
    info: dict = {"isa": None, "vec_bytes": None, "state_block": None}
    if hasattr(lib, "sureflow_kernel_isa"):
        lib.sureflow_kernel_isa.restype = ctypes.c_char_p
        info["isa"] = lib.sureflow_kernel_isa().decode()
    for name in ("vec_bytes", "state_block"):
        fn = getattr(lib, f"sureflow_kernel_{name}", None)
        if fn is not None:
            fn.restype = ctypes.c_int64
            info[name] = int(fn())
    return info


@contextlib.contextmanager
def use_kernels(lib: ctypes.CDLL) -> Iterator[ctypes.CDLL]:
    """Routes every fused-kernel call of this process to ``lib`` (from
    :func:`load_kernel_variant`) for the duration.

    Examples:
        >>> import torch
        >>> from sureflow_rl.ops import selective_scan_fn
        >>> u, dt = torch.randn(1, 20, 5), torch.randn(1, 20, 5)
        >>> A, Bm, Cm = -torch.rand(20, 4), torch.randn(1, 4, 5), torch.randn(1, 4, 5)
        >>> best = buildable_variants()[0]  # the default build's: no second compilation
        >>> with use_kernels(load_kernel_variant(best)) as lib:
        ...     out = selective_scan_fn(u, dt, A, Bm, Cm, backend="fused")
        >>> torch.allclose(out, selective_scan_fn(u, dt, A, Bm, Cm, backend="torch"), atol=1e-5)
        True
        >>> kernel_info(lib)["isa"] == best
        True
    """
    global _OVERRIDE
    old, _OVERRIDE = _OVERRIDE, lib
    try:
        yield lib
    finally:
        _OVERRIDE = old


_WARNED_FALLBACK = False


# evaluated once when torch.compile traces a caller (the lock, environment and file system are
# not traceable), and a constant in the compiled graph
@torch.compiler.assume_constant_result
def cpu_kernels_available() -> bool:
    """Whether CPU tensors go through the fused kernels (builds them on the first call).

    ``False`` when ``SUREFLOW_KERNEL_BACKEND=torch``, or (with ``auto``) when they cannot be
    built; the reason is logged once as a warning. With ``fused`` a failed build raises.

    Examples:
        >>> isinstance(cpu_kernels_available(), bool)
        True
    """
    global _WARNED_FALLBACK
    backend = kernel_backend()
    if backend == "torch":
        return False
    if _ERROR is not None and backend == "auto":
        return False  # known unavailable and already warned: no exception on the hot path
    try:
        load_cpu_kernels()
    except CPUKernelsUnavailable as err:
        if backend == "fused":
            raise
        if not _WARNED_FALLBACK:
            # the message, not the exception: a handler that keeps records (pytest, a memory
            # handler) would otherwise keep the exception's frames and their tensors alive
            logger.warning(
                "fused CPU kernels unavailable, using the PyTorch versions: %s", str(err)
            )
            _WARNED_FALLBACK = True
        return False
    return True
