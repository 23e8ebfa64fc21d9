"""The native kernels built for another -march target ($NGPKIT_NATIVE_ARCH): the name is checked,
and the AVX2 + FMA build (x86-64-v3) passes every kernel's parity tests against its PyTorch
reference, so that the AVX2 paths are tested on a CPU that would otherwise build AVX-512 ones."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from ngpkit.ops import native

ROOT = Path(__file__).resolve().parents[1]
KERNEL_TESTS = ("test_composite.py", "test_fused_mlp.py", "test_hashgrid.py", "test_hashgrid_half.py",
                "test_mesh_sdf.py", "test_ops_pdf.py", "test_raymarch.py", "test_memprobe.py")
X86_64_V3 = {"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "movbe", "xsave"}


def _cpu_flags() -> set[str]:
    """The CPU's feature flags, from the line the native build's key reads."""
    return set(native._cpu_flags().partition(":")[2].split())


def test_the_target_is_native_unless_the_variable_names_another(monkeypatch):
    monkeypatch.delenv(native.ARCH_VARIABLE, raising=False)
    assert native.target_arch() == "native" and "-march=native" in native.native_spec().cflags
    monkeypatch.setenv(native.ARCH_VARIABLE, "x86-64-v3")
    spec = native.native_spec()
    assert "-march=x86-64-v3" in spec.cflags and "-march=native" not in spec.cflags
    monkeypatch.setenv(native.ARCH_VARIABLE, "x86-64-v3; rm -rf /")
    with pytest.raises(native.NativeBuildError, match="NGPKIT_NATIVE_ARCH.*not a compiler -march target"):
        native.native_spec()


def test_the_avx2_build_passes_the_kernel_parity_tests():
    if platform.machine() not in ("x86_64", "AMD64") or not X86_64_V3 <= _cpu_flags():
        pytest.skip(f"this CPU ({platform.machine()}) cannot run an x86-64-v3 (AVX2 + FMA) build")
    env = {**os.environ, native.ARCH_VARIABLE: "x86-64-v3"}
    env.pop("NGPKIT_NO_NATIVE", None)
    built = subprocess.run([sys.executable, "-c", "from ngpkit.ops import native; print(native.build().info['flags'])"],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert built.returncode == 0, built.stderr[-2000:]
    assert "-march=x86-64-v3" in built.stdout
    tests = [str(ROOT / "tests" / name) for name in KERNEL_TESTS]
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests], cwd=ROOT,
                            env=env, capture_output=True, text=True, timeout=900)
    summary = result.stdout.strip().splitlines()[-1] if result.stdout.strip() else ""
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert " passed" in summary and "failed" not in summary and "error" not in summary, summary
