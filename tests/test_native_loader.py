"""The one native binding module: every kernel family is a submodule of it, and a failed build
warns once and sends every op to its PyTorch reference."""

from __future__ import annotations

import warnings

import pytest
import torch

from ngpkit.errors import NgpError
from ngpkit.ops import backend, native
from ngpkit.ops.composite import composite


def test_every_family_is_a_submodule_of_one_extension():
    modules = {name: native.load(name) for name in native.KERNELS}
    assert all(m is not None for m in modules.values()), "the native extension failed to build"
    parents = {m.__name__.rsplit(".", 1)[0] for m in modules.values()}
    assert parents == {"ngpkit_native"}
    assert {m.__name__.rsplit(".", 1)[1] for m in modules.values()} == set(native.KERNELS)
    for name, fn in [("composite", "forward"), ("hashgrid", "backward_table"), ("mesh_sdf", "bvh_build"),
                     ("mlp", "amx_available"), ("raymarch", "march")]:
        assert callable(getattr(modules[name], fn))


def test_unknown_family_is_an_error():
    with pytest.raises(ValueError, match="unknown native kernel family 'nope'"):
        native.load("nope")


@pytest.fixture
def broken_sources(tmp_path, monkeypatch):
    """Sources that cannot compile, a fresh cache and no extension loaded (all undone afterwards)."""
    csrc = tmp_path / "csrc"
    csrc.mkdir()
    for name in ("bindings", *native.KERNELS):
        (csrc / f"{name}.cpp").write_text("#error this source is deliberately broken\n")
    monkeypatch.setattr(native, "CSRC", csrc)
    monkeypatch.setattr(native, "_extension", native._UNBUILT)
    monkeypatch.setenv("NGPKIT_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("NGPKIT_NO_NATIVE", raising=False)
    previous = backend.get_backend()
    yield
    backend.set_backend(previous)


def _packed_inputs():
    g = torch.Generator().manual_seed(0)
    sig = torch.rand(6, generator=g) * 3
    rgb = torch.rand(6, 3, generator=g)
    deltas = torch.full((6,), 0.25)
    t_mids = torch.tensor([0.1, 0.35, 0.6, 0.85, 0.1, 0.35])
    ray_indices = torch.tensor([0, 0, 0, 0, 1, 1])
    return sig, rgb, deltas, t_mids, ray_indices


def test_failed_build_warns_once_and_falls_back(broken_sources):
    with pytest.warns(RuntimeWarning, match="native kernels could not be built"):
        assert native.load("hashgrid") is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning
        assert all(native.load(name) is None for name in native.KERNELS)
        backend.set_backend("auto")
        inputs = _packed_inputs()
        assert not backend.use_native("composite", inputs[0])
        auto = composite(*inputs, n_rays=2)
    backend.set_backend("torch")
    reference = composite(*inputs, n_rays=2)
    for name in ("rgb", "opacity", "depth", "weights"):
        torch.testing.assert_close(getattr(auto, name), getattr(reference, name))
    backend.set_backend("native")
    with pytest.raises(NgpError, match="'composite' extension failed to build"):
        backend.use_native("composite", inputs[0])
