"""Outputs computed once: the hash encoding and the fused MLP take their own forward's output
(`precomputed`) and differentiate as without it; a compacting training step hands the density
pass's rows to the differentiable pass and trains exactly as when it computes them again."""

from __future__ import annotations

import pytest
import torch
from tiny_run import build_task

from ngpkit.data.synthetic import generate
from ngpkit.errors import NgpError
from ngpkit.fields.ngp import GeometryRows
from ngpkit.ops import backend
from ngpkit.ops.hashgrid import HashGridMeta, hash_encode, new_table
from ngpkit.ops.mlp import fused_mlp
from ngpkit.ops.native import load

TINY = {"n_levels": 8, "log2_T": 14, "model.n_max": 256, "target_samples": 1 << 13, "sampler": "grid",
        "sampler.resolution": 32, "sampler.warmup": 2, "sampler.update_every": 2, "precision": "fp32"}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return generate(tmp_path_factory.mktemp("precomputed") / "scene", res=32, views=8)


@pytest.fixture
def native_backend():
    assert load("hashgrid") is not None and load("mlp") is not None, "the native extensions failed to build"
    previous = backend.get_backend()
    backend.set_backend("native")
    yield
    backend.set_backend(previous)


def _grads(loss: torch.Tensor, tensors: list[torch.Tensor]) -> list[torch.Tensor]:
    return list(torch.autograd.grad(loss, tensors))


def test_hash_encoding_takes_its_precomputed_output(native_backend):
    """With `precomputed` the native op returns those values (it does not encode again) and its
    gradients, to the table and to the points, are those of the op without it."""
    g = torch.Generator().manual_seed(11)
    meta = HashGridMeta.create(3, n_levels=6, n_features=2, log2_T=12, n_min=4, n_max=96)
    table = new_table(meta)
    table.copy_(torch.randn(table.shape, generator=g) * 0.1)
    table.requires_grad_()
    x = torch.rand(700, 3, generator=g).requires_grad_()
    weight = torch.randn(700, meta.output_dim, generator=g)
    plain = hash_encode(x, table, meta)
    with torch.no_grad():
        before = hash_encode(x, table, meta)
    assert torch.equal(before, plain)
    marker = before.clone()
    marker[0, 0] += 1.0  # a value the encoding would not compute: shows the op took what it was given
    taken = hash_encode(x, table, meta, precomputed=marker)
    assert torch.equal(taken, marker)
    reused = hash_encode(x, table, meta, precomputed=before)
    for a, b in zip(_grads((plain * weight).sum(), [table, x]), _grads((reused * weight).sum(), [table, x])):
        assert torch.equal(a, b)
    with pytest.raises(NgpError, match="precomputed"):
        hash_encode(x, table, meta, precomputed=before[:-1])


def test_fused_mlp_takes_its_precomputed_output(native_backend):
    g = torch.Generator().manual_seed(12)
    weights = [(torch.randn(o, i, generator=g) / i**0.5).requires_grad_() for i, o in ((32, 64), (64, 64), (64, 16))]
    x = torch.randn(300, 32, generator=g).requires_grad_()
    weight = torch.randn(300, 16, generator=g)
    plain = fused_mlp(x, weights, output_activation="sigmoid")
    with torch.no_grad():
        before = fused_mlp(x, weights, output_activation="sigmoid")
    assert torch.equal(before, plain)
    marker = before.clone()
    marker[3, 2] = 7.0
    assert torch.equal(fused_mlp(x, weights, output_activation="sigmoid", precomputed=marker), marker)
    reused = fused_mlp(x, weights, output_activation="sigmoid", precomputed=before)
    for a, b in zip(_grads((plain * weight).sum(), [x, *weights]), _grads((reused * weight).sum(), [x, *weights])):
        assert torch.equal(a, b)
    with pytest.raises(NgpError, match="precomputed"):
        fused_mlp(x, weights, precomputed=before[:, :8])


def test_the_reference_backend_computes_again_and_keeps_no_rows(scene):
    """Where the reference runs, a precomputed output could not save the forward (it must run to
    be differentiated): the op computes it again, and the field keeps no rows to hand over."""
    g = torch.Generator().manual_seed(13)
    meta = HashGridMeta.create(3, n_levels=4, n_features=2, log2_T=10, n_min=4, n_max=32)
    table = torch.randn(meta.total_entries, 2, generator=g)
    x = torch.rand(50, 3, generator=g)
    previous = backend.get_backend()
    backend.set_backend("torch")
    try:
        wrong = torch.zeros(50, meta.output_dim)
        assert torch.equal(hash_encode(x, table, meta, precomputed=wrong), hash_encode(x, table, meta))
        field = build_task("ngp", scene, **TINY)[0].field
        sigma, rows = field.geometry_rows(torch.rand(40, 3, generator=g))
        assert rows is None and sigma.shape == (40,)
    finally:
        backend.set_backend(previous)


def test_gathering_rows_from_parts_is_indexing_their_concatenation():
    g = torch.Generator().manual_seed(14)
    parts = [GeometryRows(torch.randn(n, 5, generator=g), torch.randn(n, 3, generator=g)) for n in (7, 0, 12, 4)]
    index = torch.randperm(23, generator=g)[:15]
    got = GeometryRows.gather(parts, index)
    assert torch.equal(got.encoded, torch.cat([p.encoded for p in parts])[index])
    assert torch.equal(got.features, torch.cat([p.features for p in parts])[index])
    parts.append(GeometryRows(torch.randn(0, 5), torch.randn(0, 3)))  # an empty last part, rows asked twice
    index = torch.randint(0, 23, (40,), generator=g)
    got = GeometryRows.gather(parts, index)
    assert torch.equal(got.encoded, torch.cat([p.encoded for p in parts])[index])
    assert torch.equal(got.features, torch.cat([p.features for p in parts])[index])


def _steps(scene, reuse: bool, steps: int = 6) -> tuple[list[float], dict[str, torch.Tensor]]:
    """Losses of `steps` compacting training steps (plain Adam), and the parameters after them,
    with the density pass's rows handed over (`reuse`) or computed again."""
    task = build_task("ngp", scene, **TINY)[0]
    assert task.sampling.compact
    field = task.field
    if not reuse:
        field.geometry_rows = lambda x: (field.density(x), None)  # the step computes them again
    optimizer = torch.optim.Adam([p for group in task.param_groups() for p in group["params"]], lr=1e-2)
    generator = torch.Generator().manual_seed(3)
    losses = []
    for step in range(steps):
        optimizer.zero_grad(set_to_none=True)
        out = task.train_step(step, generator)
        out.loss.backward()
        optimizer.step()
        task.after_step(step + 1, generator)
        losses.append(float(out.loss.detach()))
    return losses, {k: v.detach().clone() for k, v in task.state_dict()["field"].items()}


def test_a_compacting_step_trains_the_same_with_the_rows_handed_over(scene, native_backend):
    """The differentiable pass's encodings and density-MLP outputs taken from the density pass:
    the same losses and parameters, bit for bit, as computing them again."""
    handed_losses, handed_params = _steps(scene, reuse=True)
    again_losses, again_params = _steps(scene, reuse=False)
    assert handed_losses == again_losses
    assert handed_params.keys() == again_params.keys()
    for name in handed_params:
        assert torch.equal(handed_params[name], again_params[name]), name


def test_the_rows_reach_the_differentiable_pass(scene, native_backend):
    """Every compacting step hands rows for every visible sample to the field's forward."""
    task = build_task("ngp", scene, **TINY)[0]
    seen = []
    forward = task.field.forward

    def spy(x, d, appearance=None, precomputed=None):
        seen.append((x.shape[0], precomputed))
        return forward(x, d, appearance, precomputed)

    task.field.forward = spy
    generator = torch.Generator().manual_seed(4)
    for step in range(4):
        task.train_step(step, generator).loss.backward()
        task.after_step(step + 1, generator)
    assert seen and all(rows is not None and rows.encoded.shape[0] == n and rows.features.shape[0] == n
                        for n, rows in seen)
