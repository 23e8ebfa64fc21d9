"""The native-kernel build: one build for concurrent processes (file lock), a cache key over
everything the build depends on but not the checkout's location, `ngp build-kernels`. A tiny C
extension stands in for the real kernels, so each build takes about a second."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from ngpkit.cli import main
from ngpkit.ops import native

TINY = textwrap.dedent("""
    #include <Python.h>
    static PyObject* answer(PyObject*, PyObject*) { return PyLong_FromLong(42); }
    static PyMethodDef methods[] = {{"answer", answer, METH_NOARGS, "42"}, {NULL, NULL, 0, NULL}};
    static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "ngpkit_tiny", NULL, -1, methods};
    PyMODINIT_FUNC PyInit_ngpkit_tiny(void) { return PyModule_Create(&module); }
""")

# A process that waits at a barrier with the others, then asks for the tiny extension. One that
# finds the build lock held says so (a file); the compile step is logged and starts only once every
# other process has found the lock held, so the others certainly wait for it (whatever the timing).
WORKER = textwrap.dedent("""
    import fcntl, json, sys, time
    from pathlib import Path
    from ngpkit.ops import native

    root, me, checkout, others = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3]), sys.argv[4].split(",")
    real, real_flock = native._compile, fcntl.flock

    def until(condition):  # another process's files: polled
        deadline = time.monotonic() + 120
        while not condition():
            assert time.monotonic() < deadline, "the other workers did not come"
            time.sleep(0.005)

    def flock(fd, operation):
        try:
            return real_flock(fd, operation)
        except BlockingIOError:
            (root / f"held_for_{me}").touch()
            raise

    def logged(spec, sources, directory, verbose):
        with open(root / "compiles.log", "a") as log:
            log.write(me + "\\n")
        until(lambda: all((root / f"held_for_{o}").exists() for o in others if o != me))
        return real(spec, sources, directory, verbose)

    fcntl.flock = flock
    native._compile = logged
    spec = native.ExtensionSpec("ngpkit_tiny", (checkout / "tiny.cpp",), (checkout / "tiny.h",), ("-O1",), ())
    (root / f"ready_{me}").touch()
    until(lambda: all((root / f"ready_{o}").exists() for o in others))
    result = native.ensure_built(spec)
    print(json.dumps({"built": result.built, "waited": result.waited, "answer": result.module.answer(),
                      "dir": str(result.directory)}))
""")


def checkout(root: Path, header: str = "// v1\n") -> Path:
    """A copy of the tiny extension's sources at its own path (as two checkouts would hold them)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "tiny.cpp").write_text(TINY)
    (root / "tiny.h").write_text(header)
    return root


def run_workers(tmp_path: Path, names: list[str]) -> dict[str, tuple[dict, str]]:
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    # The worker imports this checkout's ngpkit whether or not it is installed.
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "NGPKIT_CACHE": str(tmp_path / "cache"),
           "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}
    env.pop("NGPKIT_NO_NATIVE", None)
    procs = {n: subprocess.Popen([sys.executable, str(script), str(tmp_path), n, str(checkout(tmp_path / f"src_{n}")),
                                  ",".join(names)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for n in names}
    out = {}
    for n, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=240)
        assert proc.returncode == 0, stderr
        out[n] = (json.loads(stdout.strip().splitlines()[-1]), stderr)
    return out


def test_two_processes_from_two_checkouts_build_once(tmp_path):
    results = run_workers(tmp_path, ["a", "b"])
    assert len((tmp_path / "compiles.log").read_text().split()) == 1  # one compile for both
    builders = [n for n, (r, _) in results.items() if r["built"]]
    assert len(builders) == 1
    builder, = builders
    waiter = "b" if builder == "a" else "a"
    assert results[waiter][0] == {**results[builder][0], "built": False, "waited": True}
    assert results[builder][0]["answer"] == 42
    assert "compiling the native kernels (ngpkit_tiny)" in results[builder][1]
    assert "waiting for another process building the native kernels" in results[waiter][1]
    assert not results[builder][0]["waited"]
    build_dir = Path(results[builder][0]["dir"])
    assert json.loads((build_dir / native.READY).read_text())["key"] == build_dir.name
    # the build command names the copies inside the build directory, never a checkout
    ninja = (build_dir / "build.ninja").read_text()
    assert str(tmp_path / "src_a") not in ninja and str(tmp_path / "src_b") not in ninja
    assert str(build_dir / "src" / "tiny.cpp") in ninja
    # a later process imports the cached build without compiling or waiting
    (tmp_path / "compiles.log").unlink()
    for name in ("a", "b"):
        (tmp_path / f"ready_{name}").unlink()
    later = run_workers(tmp_path, ["c"])["c"][0]
    assert later == {**results[builder][0], "built": False, "waited": False}
    assert not (tmp_path / "compiles.log").exists()


def spec_at(path: Path, **changes) -> native.ExtensionSpec:
    fields = {"name": "ngpkit_tiny", "sources": (path / "tiny.cpp",), "headers": (path / "tiny.h",),
              "cflags": ("-O1",), "ldflags": (), **changes}
    return native.ExtensionSpec(**fields)


def test_key_covers_what_the_build_depends_on_but_not_where_it_lives(tmp_path, monkeypatch):
    a, b = checkout(tmp_path / "a"), checkout(tmp_path / "b")
    key = native.build_key(spec_at(a))
    assert native.build_key(spec_at(b)) == key  # another checkout, same build
    assert native.build_key(spec_at(a, cflags=("-O3",))) != key
    assert native.build_key(spec_at(a, ldflags=("-fopenmp",))) != key
    assert native.build_key(spec_at(checkout(tmp_path / "c", header="// v2\n"))) != key  # a header changed
    (tmp_path / "c" / "tiny.h").write_text("// v1\n")
    assert native.build_key(spec_at(tmp_path / "c")) == key
    with monkeypatch.context() as m:
        m.setattr(native, "_compiler", lambda: "/usr/bin/g++\ng++ (other) 99.0")
        assert native.build_key(spec_at(a)) != key
    with monkeypatch.context() as m:
        m.setattr(torch, "__version__", "0.0.0")
        assert native.build_key(spec_at(a)) != key
    with monkeypatch.context() as m:
        m.setattr(native, "_cpu_flags", lambda: "flags : sse2")
        assert native.build_key(spec_at(a)) != key
    (a / "tiny.h").unlink()
    with pytest.raises(native.NativeBuildError, match="missing kernel sources: tiny.h"):
        native.build_key(spec_at(a))


@pytest.fixture
def tiny_native(tmp_path, monkeypatch):
    """`ngp build-kernels` pointed at the tiny extension in a fresh cache (all undone afterwards)."""
    src = checkout(tmp_path / "src")
    monkeypatch.setattr(native, "native_spec", lambda: spec_at(src))
    monkeypatch.setattr(native, "_extension", native._UNBUILT)
    monkeypatch.setenv("NGPKIT_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("NGPKIT_NO_NATIVE", raising=False)
    return src


def test_build_kernels_command_builds_then_finds_the_cache(tiny_native, capsys):
    assert main(["build-kernels", "--json"]) == 0
    out = capsys.readouterr()
    first = json.loads(out.out)
    assert first["built"] and not first["waited"] and Path(first["directory"]).is_dir()
    assert "compiling the native kernels (ngpkit_tiny)" in out.err  # the progress goes to stderr
    assert main(["build-kernels"]) == 0
    assert capsys.readouterr().out.strip() == f"the native kernels are already built (cached): {first['directory']}"
    assert main(["build-kernels", "--force", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["built"]


def test_build_kernels_failures_are_one_line_errors(tiny_native, monkeypatch, capsys):
    (tiny_native / "tiny.cpp").write_text("#error deliberately broken\n")
    assert main(["build-kernels"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    said, last = err.strip().splitlines()[-2:]
    assert said.startswith("compiling the native kernels (ngpkit_tiny)") and ": failed after " in said
    assert last.startswith("ngp: error: the native kernels could not be built: RuntimeError: tiny.cpp:1:2: error: "
                           "#error deliberately broken (set NGPKIT_VERBOSE_BUILD=1")
    assert not list((Path(os.environ["NGPKIT_CACHE"]) / "extensions").glob(f"*/{native.READY}"))
    monkeypatch.setenv("NGPKIT_NO_NATIVE", "1")
    assert main(["build-kernels"]) == 2
    assert "NGPKIT_NO_NATIVE is set" in capsys.readouterr().err
