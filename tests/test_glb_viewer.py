"""A textured GLB written by `ngp export mesh --texture --format glb` opens in trimesh and is drawn,
textured and not blank, by ngpkit's own WebGL viewer (the capture page's) in headless Chromium
(required in CI); a file that is no GLB is one line on the page, not a blank canvas."""

from __future__ import annotations

import numpy as np
import trimesh
from browser_support import glb_check, require_browser
from test_export_radiance import _density_range
from tiny_run import make_tiny_run

from ngpkit.capture.page import write_mesh_page
from ngpkit.cli import main as ngp
from ngpkit.runs import open_run


def test_an_exported_glb_draws_textured_in_headless_chromium(tmp_path):
    require_browser()
    run = make_tiny_run(tmp_path, steps=40)
    lo, hi = _density_range(open_run(run).task)
    glb = tmp_path / "mesh.glb"
    assert ngp(["export", "mesh", str(run), "--res", "32", "--threshold", str(lo + 0.3 * (hi - lo)), "--min-piece",
                "0", "--texture", "--format", "glb", "--texture-size", "64", "--faces", "500", "--out", str(glb)]) == 0
    mesh = trimesh.load(glb, force="mesh", process=False)
    texture = np.asarray(mesh.visual.material.baseColorTexture.convert("RGB"))
    assert len(mesh.faces) > 50 and texture.shape == (64, 64, 3) and texture.std() > 1.0
    log = glb_check().check_glb(glb, tmp_path / "shot.png")  # AssertionError when blank
    assert f"{len(mesh.faces):,} triangles" in "\n".join(log)
    from PIL import Image

    shot = np.asarray(Image.open(tmp_path / "shot.png").convert("RGB")).astype(np.float64)
    assert shot.std() > 5.0


def test_a_file_that_is_no_glb_is_one_line_on_the_page(tmp_path):
    require_browser()
    check = glb_check()
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"solid nothing\n" * 4)
    page = write_mesh_page(tmp_path / "page", bad)
    with check.browser() as driver:
        driver.get(page.as_uri())
        state, status = check.viewer_state(driver)
    assert state == "error" and status == "cannot show the mesh: not a GLB file", status
