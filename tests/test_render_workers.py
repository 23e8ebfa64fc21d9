"""Frames rendered by worker threads (`ngpkit.render.workers`): the same pixels as one thread
rendering chunk after chunk, for both Instant-NGP samplers and the floater report; the helper keeps
order, gradient mode and the caller's thread count, and stops at the first error."""

from __future__ import annotations

import functools
import threading
import time

import numpy as np
import pytest
import torch
from test_render_settings import COMMON, GRID

import ngpkit.tasks.radiance as radiance
from ngpkit.cli import main as ngp
from ngpkit.data.synthetic import generate
from ngpkit.render.workers import map_in_workers
from ngpkit.runs import open_run


def test_results_come_in_order_with_the_callers_gradient_mode_and_one_thread_each():
    def probe(i: int) -> tuple[int, bool, int, str]:
        time.sleep(0.01 * (i % 3))  # finish out of order
        return i * i, torch.is_grad_enabled(), torch.get_num_threads(), threading.current_thread().name

    threads = torch.get_num_threads()
    with torch.no_grad():
        out = map_in_workers(probe, range(12), workers=2)
    assert [o[0] for o in out] == [i * i for i in range(12)]
    assert not any(o[1] for o in out)
    assert {o[2] for o in out} == {1} and threading.current_thread().name not in {o[3] for o in out}
    assert map_in_workers(probe, range(4), workers=2)[0][1]  # gradients on where the caller has them on
    assert torch.get_num_threads() == threads


def test_the_callers_thread_does_the_work_where_workers_would_not_help():
    def name(_: int) -> str:
        return threading.current_thread().name

    here = threading.current_thread().name
    assert map_in_workers(name, range(3), workers=1) == [here] * 3
    assert map_in_workers(name, [0], workers=2) == [here]
    assert map_in_workers(name, range(3), device="cuda", workers=2) == [here] * 3  # kernels run on the device
    nested = map_in_workers(lambda _: map_in_workers(name, range(2), workers=2), range(2), workers=2)
    assert all(inner[0] == inner[1] for inner in nested)  # a worker's own items stay in that worker


def test_an_error_stops_the_items_not_yet_started_and_reaches_the_caller():
    started = []

    def work(i: int) -> int:
        started.append(i)
        if i == 0:
            raise ValueError("chunk 0 failed")
        time.sleep(0.05)
        return i

    with pytest.raises(ValueError, match="chunk 0 failed"):
        map_in_workers(work, range(50), workers=2)
    assert len(started) < 50


@pytest.fixture(scope="module", params=["forward-facing", "object"])
def task(request, tmp_path_factory):
    """A briefly trained Instant-NGP run of each sampler (proposal networks; the occupancy grid),
    its chunks small enough that a 24 x 24 frame takes several."""
    root = tmp_path_factory.mktemp("workers")
    scene = generate(root / "scene", res=24, views=6, layout=request.param)
    sampler = GRID if request.param == "object" else []
    assert ngp(["train", str(scene), *COMMON, "--out", str(root / "run"), *sampler]) == 0
    opened = open_run(root / "run", images=False).task
    opened.chunk = 100
    return opened


def test_a_frame_and_its_floater_report_are_the_same_as_rendered_serially(task, monkeypatch):
    scene = task.scene
    index = int(scene.split_indices("train")[0])
    together = task.render_view(scene, index)
    near_together = task.near_weight_share(scene, index, together["opacity"])
    # every chunked loop of a render (its frame, the proposal networks' shared histograms, the floater report)
    monkeypatch.setattr(radiance, "map_in_workers", functools.partial(map_in_workers, workers=1))
    serial = task.render_view(scene, index)
    assert set(together) == set(serial)
    for key in serial:
        np.testing.assert_array_equal(together[key], serial[key])
    assert float(serial["opacity"].max()) > 0  # the field renders something to compare
    assert task.near_weight_share(scene, index, serial["opacity"]) == near_together
