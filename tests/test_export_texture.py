"""Textured mesh export (`ngpkit.export.texture`): the synthetic scene's exact surface with a known
albedo (colour noise in world coordinates), decimated, unwrapped and baked; the texture sampled
at random surface points (bilinearly, through the mesh's own UVs) must match the albedo there,
and the GLB and OBJ files must hold what was baked, in the dataset's frame (+Y up for glTF)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from test_export_radiance import RESOLUTION, AnalyticField, _density_range, grid_spacing, rotated_frame
from tiny_run import make_tiny_run

from ngpkit.cli import main as ngp
from ngpkit.data.synthetic import scene_sdf, texture
from ngpkit.errors import NgpError
from ngpkit.export.geometry import export_textured_mesh
from ngpkit.export.texture import Z_UP_TO_Y_UP, dilate, rasterize_uv, unit_normals
from ngpkit.runs import open_run

FACES = 20_000
SIZE = 1024
CELL = 0.25  # the albedo's noise cell (world units): features a few texels wide at 1024^2


class AlbedoField(AnalyticField):
    """The analytic solid whose colour is the synthetic scenes' colour noise at the world point."""

    def query(self, points, dirs):
        density, _ = super().query(points, dirs)
        world = self.normalization.points_to_world(points.double().numpy())
        return density, torch.as_tensor(texture(world, cell_scale=CELL), dtype=torch.float32)


@pytest.fixture(scope="module")
def field() -> AlbedoField:
    field = AlbedoField(rotated_frame(), 1.0)
    field.voxel = grid_spacing(field, RESOLUTION)
    return field


def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The image (row 0 at v = 1) at UVs, bilinearly between texel centres."""
    size = image.shape[0]
    x, y = uv[:, 0] * size - 0.5, (1.0 - uv[:, 1]) * size - 0.5
    x0, y0 = np.clip(np.floor(x).astype(int), 0, size - 2), np.clip(np.floor(y).astype(int), 0, size - 2)
    fx, fy = np.clip(x - x0, 0, 1)[:, None], np.clip(y - y0, 0, 1)[:, None]
    img = image.astype(np.float64) / 255.0
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def surface_samples(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3), their UVs (N, 2)) uniformly over the surface: faces drawn by area, then a
    uniformly random barycentric point of each."""
    rng = np.random.default_rng(seed)
    area = np.asarray(mesh.area_faces, np.float64)
    faces = rng.choice(len(mesh.faces), count, p=area / area.sum())
    w = rng.dirichlet(np.ones(3), count)
    corners = np.asarray(mesh.faces)[faces]
    points = np.einsum("nk,nkd->nd", w, np.asarray(mesh.vertices)[corners])
    uvs = np.einsum("nk,nkd->nd", w, np.asarray(mesh.visual.uv)[corners])
    return points, uvs


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(-10.0 * np.log10(np.mean((a - b) ** 2)))


def test_the_baked_texture_holds_the_albedo_at_surface_points(field, tmp_path):
    files, _, kept = export_textured_mesh(field, tmp_path / "mesh.glb", resolution=RESOLUTION, threshold=50.0,
                                          faces=FACES, texture_size=SIZE)
    assert files == [tmp_path / "mesh.glb"] and abs(kept - FACES) <= 0.02 * FACES
    mesh = trimesh.load(files[0], force="mesh", process=False)
    assert len(mesh.faces) == kept
    image = np.asarray(mesh.visual.material.baseColorTexture.convert("RGB"))
    assert image.shape == (SIZE, SIZE, 3)
    points_y_up, uvs = surface_samples(mesh, 20_000)
    world = points_y_up @ Z_UP_TO_Y_UP  # glTF is +Y up: back to the dataset's +Z up
    # the decimated surface stays within a grid cell of the analytic one
    assert np.percentile(np.abs(scene_sdf(world)), 95) < grid_spacing(field, RESOLUTION)
    baked, truth = bilinear(image, uvs), texture(world, cell_scale=CELL)
    # measured 38.8 dB (20,000 faces, 1024^2; 48.3 with noise cells twice as large); a texture of
    # one mean colour scores 11.3
    assert psnr(baked, truth) > 35.0, psnr(baked, truth)
    assert psnr(baked, truth) > psnr(np.broadcast_to(truth.mean(0), truth.shape), truth) + 10.0


def test_obj_writes_its_material_and_texture_beside_it(field, tmp_path):
    files, _, _ = export_textured_mesh(field, tmp_path / "mesh.obj", resolution=48, threshold=50.0, faces=2_000,
                                       texture_size=256)
    assert [f.name for f in files] == ["mesh.obj", "mesh.mtl", "mesh.png"] and all(f.is_file() for f in files)
    assert "mtllib mesh.mtl" in files[0].read_text() and "map_Kd mesh.png" in files[1].read_text()
    mesh = trimesh.load(files[0], force="mesh", process=False)
    points, _ = surface_samples(mesh, 2_000)
    assert np.percentile(np.abs(scene_sdf(points)), 95) < 2 * grid_spacing(field, 48)  # the dataset's frame, as is
    assert Image.open(files[2]).size == (256, 256)
    assert not list(tmp_path.glob(".*"))  # no temporaries left


def test_rasterizing_covers_each_texel_of_a_triangle_once():
    uvs = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    rows, cols, hits = rasterize_uv(uvs, np.array([[0, 1, 2], [0, 2, 3]]), 16, chunk=50)
    assert len(rows) == 256 and len(set(zip(rows.tolist(), cols.tolist()))) == 256  # the square, each texel once
    np.testing.assert_allclose(hits[:, 1:].sum(axis=1), 1.0)
    image = np.zeros((4, 4, 3), np.float32)
    image[1, 1] = 1.0
    filled = np.zeros((4, 4), bool)
    filled[1, 1] = True
    grown = dilate(image, filled, passes=1)
    assert grown[0, 1, 0] == grown[1, 0, 0] == 1.0 and grown[0, 0, 0] == 0.0


def test_normals_that_cancel_take_the_faces_own():
    """Interpolated vertex normals that cancel (a fold) or a degenerate face: a unit direction, never
    the zero vector (the colour network would look along NaN)."""
    triangles = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [1, 0, 0], [2, 0, 0]],
                          [[0, 0, 0], [0, 2, 0], [0, 0, 1]]], np.float64)
    normal = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    unit = unit_normals(normal, triangles)
    np.testing.assert_allclose(unit, [[0, 0, 1], [0, 0, 1], [1, 0, 0]])
    assert np.isfinite(unit).all()


def test_bad_options_are_one_line_errors(field, tmp_path):
    with pytest.raises(NgpError, match="a textured mesh is written as .glb or .obj"):
        export_textured_mesh(field, tmp_path / "mesh.ply", resolution=32, threshold=50.0, texture_size=64)
    with pytest.raises(NgpError, match="--texture-size must be in"):
        export_textured_mesh(field, tmp_path / "mesh.glb", resolution=32, threshold=50.0, texture_size=8)
    assert not list(tmp_path.iterdir())


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_tiny_run(tmp_path_factory.mktemp("textured"), steps=40)


def test_the_command_writes_a_decimated_textured_mesh(run_dir, tmp_path, capsys):
    lo, hi = _density_range(open_run(run_dir).task)
    level = str(lo + 0.3 * (hi - lo))
    common = ["export", "mesh", str(run_dir), "--res", "24", "--threshold", level, "--min-piece", "0"]
    assert ngp([*common, "--out", str(tmp_path / "m"), "--texture", "--format", "glb", "--texture-size", "64",
                "--faces", "300"]) == 0
    assert "a 64x64 texture" in capsys.readouterr().out
    mesh = trimesh.load(tmp_path / "m.glb", force="mesh", process=False)
    assert 0 < len(mesh.faces) <= 330 and mesh.visual.material.baseColorTexture.size == (64, 64)
    assert ngp([*common, "--out", str(tmp_path / "plain.ply"), "--faces", "300"]) == 0
    assert 0 < len(trimesh.load(tmp_path / "plain.ply", process=False).faces) <= 330


def test_a_textured_mesh_is_decimated_by_default(run_dir, tmp_path, monkeypatch):
    """Without --faces, --texture decimates to DEFAULT_TEXTURE_FACES (an undecimated surface would
    keep xatlas busy for minutes); a plain mesh keeps every face."""
    import ngpkit.commands.export as export_command

    lo, hi = _density_range(open_run(run_dir).task)
    common = ["export", "mesh", str(run_dir), "--res", "24", "--threshold", str(lo + 0.3 * (hi - lo)), "--min-piece", "0"]
    assert ngp([*common, "--out", str(tmp_path / "full.ply")]) == 0
    full = len(trimesh.load(tmp_path / "full.ply", process=False).faces)
    monkeypatch.setattr(export_command, "DEFAULT_TEXTURE_FACES", full // 4)
    assert ngp([*common, "--out", str(tmp_path / "m.glb"), "--texture", "--texture-size", "32"]) == 0
    faces = len(trimesh.load(tmp_path / "m.glb", force="mesh", process=False).faces)
    assert full > 200 and 0 < faces <= 1.1 * (full // 4)


@pytest.mark.parametrize("argv, message", [
    (["--out", "m.glb"], "mesh output must be .ply or .obj (.glb with --texture)"),
    (["--out", "m.ply", "--texture-size", "64"], "--texture-size sets the size of a baked texture: add --texture"),
    (["--out", "m.ply", "--texture"], "a textured mesh is written as .glb or .obj"),
    (["--out", "m.glb", "--texture", "--texture-size", "8"], "--texture-size must be in [16, 16384], got 8"),
    (["--out", "m.ply", "--faces", "2"], "--faces must be at least 4, got 2"),
    (["--out", "m.ply", "--format", "glb"], "--format names a textured mesh's file kind: add --texture"),
    (["--out", "m.obj", "--texture", "--format", "glb"], "--format glb but --out"),
])
def test_bad_export_options_are_one_line_errors(run_dir, tmp_path, capsys, argv, message):
    argv = [a if not a.startswith("m.") else str(tmp_path / a) for a in argv]
    assert ngp(["export", "mesh", str(run_dir), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ngp: error: ") and message in err and "Traceback" not in err, err
    assert not list(tmp_path.iterdir())
