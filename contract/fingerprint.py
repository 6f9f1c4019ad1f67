"""The platform a process computes on: what, besides the sources, decides the last bit of its
numbers (docs/model.md, "The same numbers on every machine, or a refusal").

The law and the leader's profiles compute with Python floats: every +, -, *, /, sqrt is an
IEEE-754 double operation, the same on every machine, but ``exp``, ``cos`` and ``sin`` are
libm's (``math``), and libm picks its kernels by CPU extension (glibc's FMA variants of exp,
sin and cos on x86-64) and changes them between versions. The world draws its loss and noise
with numpy's generators, and the scenario generator and the batch engine run numpy's kernels,
which numpy also picks by CPU extension (SSE4, AVX2, AVX-512). So a platform is:

* ``machine``: the architecture (``x86_64``, ``aarch64``);
* ``cpu``: the CPU extensions that pick libm's and numpy's kernels (:data:`KERNEL_FLAGS`), sorted;
* ``libm``: the C library that holds libm, with its version (``glibc 2.36``);
* ``python``: the interpreter and its version (``CPython 3.11.7``: ``sum`` of floats, float
  parsing and printing are the interpreter's);
* ``numpy``: numpy's version, read from its installed metadata without importing it (a
  follower does not import numpy);
* ``maths``: sha256 (16 hex digits) of libm's exp, sin, cos, sqrt and pow on fixed arguments
  spread over the ranges the law and the profiles use: two hosts whose libm differs on one of
  them differ here, whatever the names above say.

Two processes are **bit-comparable** when every field is equal. This is deliberately strict:
the fields cannot prove that two platforms agree on every argument, and the cost of a false
refusal is a flag (``--allow-platform-mismatch``), the cost of a false acceptance a number that
differs silently. Computing it costs a few milliseconds, once per process.
"""

from __future__ import annotations

import hashlib
import math
import os
import platform
import struct
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path

UNKNOWN = "unknown"
# The CPU extensions by which glibc's libm (ifuncs: fma, fma4, avx2) and numpy's dispatcher
# (sse4.1 ... avx512 on x86-64; asimd, sve on arm64) choose a kernel. Others (aes, rdrand...)
# change no float result and would only refuse hosts that agree.
KERNEL_FLAGS = frozenset(
    {
        "sse4_1",
        "sse4_2",
        "avx",
        "f16c",
        "fma",
        "fma4",
        "avx2",
        "avx512f",
        "avx512cd",
        "avx512vl",
        "avx512bw",
        "avx512dq",
        "avx512ifma",
        "avx512vbmi",
        "avx512_vbmi2",
        "avx512_bitalg",
        "avx512_vpopcntdq",
        "avx512_fp16",
        "asimd",
        "asimdhp",
        "sve",
        "sve2",
    }
)
FIELDS = ("machine", "cpu", "libm", "python", "numpy", "maths")


@dataclass(frozen=True)
class PlatformInfo:
    """One process's platform (the module's docstring says what each field is)."""

    machine: str
    cpu: str
    libm: str
    python: str
    numpy: str
    maths: str

    def as_dict(self) -> dict[str, str]:
        return {name: getattr(self, name) for name in FIELDS}

    @classmethod
    def from_dict(cls, data: object) -> PlatformInfo | None:
        """The PlatformInfo in a message or a log, or None when it is missing or malformed."""
        if not isinstance(data, dict):
            return None
        values = [data.get(name) for name in FIELDS]
        if not all(isinstance(v, str) and len(v) <= 400 for v in values):
            return None
        return cls(*values)  # type: ignore[arg-type]  # every value is a str (checked above)

    def differences(self, other: PlatformInfo) -> list[str]:
        """The fields that differ, each as 'name: ours vs theirs' ("cpu: avx avx2 fma vs ...")."""
        return [
            f"{name} {getattr(self, name) or '-'} vs {getattr(other, name) or '-'}"
            for name in FIELDS
            if getattr(self, name) != getattr(other, name)
        ]

    def bit_comparable(self, other: PlatformInfo) -> bool:
        """Every field equal: the same numbers, to the bit, as far as this project can tell."""
        return self == other

    def describe(self) -> str:
        """One line: 'x86_64 (avx avx2 fma sse4_2), glibc 2.36, CPython 3.11.7, numpy 2.4.6,
        maths 1f0c...'."""
        return (
            f"{self.machine} ({self.cpu or 'no kernel flags'}), {self.libm}, {self.python}, "
            f"numpy {self.numpy}, maths {self.maths}"
        )


def cpu_flags(cpuinfo: str | None = None) -> str:
    """The kernel-picking CPU extensions of this machine (of the first CPU in /proc/cpuinfo), sorted
    and space-separated; "unknown" where there is no /proc/cpuinfo."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
                for line in fh:
                    if line.startswith(("flags", "Features")):
                        cpuinfo = line
                        break
        except OSError:
            return UNKNOWN
        if cpuinfo is None:
            return UNKNOWN
    for line in cpuinfo.splitlines():
        head, sep, flags = line.partition(":")
        if sep and head.strip() in ("flags", "Features"):
            return " ".join(sorted(KERNEL_FLAGS.intersection(flags.split())))
    return UNKNOWN


def libm_name() -> str:
    """The C library that holds libm, and its version: 'glibc 2.36'; 'unknown' if it does not
    say."""
    try:
        name = os.confstr("CS_GNU_LIBC_VERSION")  # glibc: instant, no file read
    except (ValueError, OSError, AttributeError):
        name = None
    if name:
        return name
    if sys.platform == "darwin":
        return f"libSystem (macOS {platform.mac_ver()[0] or UNKNOWN})"
    lib, version = platform.libc_ver()
    return f"{lib} {version}".strip() or UNKNOWN


def numpy_version() -> str:
    """numpy's version from its installed metadata (``numpy-X.Y.Z.dist-info``) without importing
    it; 'none' when numpy is not installed."""
    import importlib.util

    spec = importlib.util.find_spec("numpy") if "numpy" not in sys.modules else None
    origin = getattr(sys.modules.get("numpy"), "__file__", None) or (spec and spec.origin)
    if not origin:
        return "none"
    site = Path(origin).resolve().parent.parent
    try:
        for entry in os.scandir(site):
            name = entry.name
            if name.startswith("numpy-") and name.endswith((".dist-info", ".egg-info")):
                return name[len("numpy-") :].rsplit(".", 1)[0]
    except OSError:
        pass
    return UNKNOWN


def maths_digest() -> str:
    """sha256 (16 hex) of libm's results on fixed arguments: exp over [-40, 40] (the CA and CP
    forces' exp(-rho), exp(rho)), cos over [0, 2 pi] (the band weights) and sin and cos over
    [-400, 400] (omega t + phase of the offsets and the leader's sinusoids), sqrt, and pow (the
    generator's n ** (1 / dim)). The arguments are irregular (a fixed linear congruential walk)
    so that no table of round values hides a kernel's difference."""
    digest = hashlib.sha256()
    pack = struct.Struct("<d").pack
    state = 0x2545F491
    for _ in range(1024):
        state = (state * 6364136223846793005 + 1442695040888963407) & 0xFFFFFFFFFFFFFFFF
        u = (state >> 11) / 9007199254740992.0  # [0, 1), 53 bits
        for value in (
            math.exp(80.0 * u - 40.0),
            math.cos(2.0 * math.pi * u),
            math.sin(800.0 * u - 400.0),
            math.cos(800.0 * u - 400.0),
            math.sqrt(1e6 * u),
            (1.0 + 999.0 * u) ** (1.0 / 3.0),
        ):
            digest.update(pack(value))
    return digest.hexdigest()[:16]


@cache
def platform_info() -> PlatformInfo:
    """This process's platform (computed once)."""
    return PlatformInfo(
        machine=platform.machine() or UNKNOWN,
        cpu=cpu_flags(),
        libm=libm_name(),
        python=f"{platform.python_implementation()} {platform.python_version()}",
        numpy=numpy_version(),
        maths=maths_digest(),
    )
