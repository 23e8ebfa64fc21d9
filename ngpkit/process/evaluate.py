"""How close processed poses are to known ones: a similarity (Umeyama) alignment of the camera
centres, then per view the rotation error (the angle of R_ref^T R_aligned) and the centre error.

Centre errors are reported relative to two lengths of the reference: `orbit radius`, the mean
distance of its cameras from the point their optical axes pass closest to (for an orbit, its
radius), and `spread`, the RMS distance of its camera centres from their mean (for a
forward-facing capture, the size of the camera path: the stricter of the two).

    python -m ngpkit.process.evaluate SCENE REFERENCE

compares SCENE/transforms.json with REFERENCE: a Blender folder (transforms_train.json), an
LLFF folder (poses_bounds.npy, images matched in name order) or another transforms.json; views
are paired by file name without extension.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from ngpkit.errors import DatasetError


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale s, rotation R, translation t minimising sum |s R src_i + t - dst_i|^2 (Umeyama 1991)."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rot = u @ sign @ vt
    var = float((a * a).sum() / len(src))
    scale = float(np.trace(np.diag(d) @ sign) / var) if var > 0 else 1.0
    return scale, rot, mu_d - scale * rot @ mu_s


def _focus(c2w: np.ndarray) -> np.ndarray:
    """Least-squares point closest to every optical axis (-z of each OpenGL camera)."""
    eye = np.eye(3)
    a, b = np.zeros((3, 3)), np.zeros(3)
    for pose in c2w:
        d = -pose[:3, 2] / np.linalg.norm(pose[:3, 2])
        m = eye - np.outer(d, d)
        a += m
        b += m @ pose[:3, 3]
    return np.linalg.lstsq(a, b, rcond=None)[0]


def pose_errors(est_c2w: np.ndarray, ref_c2w: np.ndarray) -> dict:
    """Errors of estimated OpenGL camera-to-world poses (N, 4, 4) against reference ones after the
    similarity that best maps the estimated centres onto the reference centres."""
    est, ref = np.asarray(est_c2w, np.float64), np.asarray(ref_c2w, np.float64)
    scale, rot, t = umeyama(est[:, :3, 3], ref[:, :3, 3])
    centres = scale * est[:, :3, 3] @ rot.T + t
    centre_err = np.linalg.norm(centres - ref[:, :3, 3], axis=-1)
    rel = np.einsum("nji,jk,nkl->nil", ref[:, :3, :3], rot, est[:, :3, :3])  # R_ref^T R R_est
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rot_err = np.degrees(np.arccos(cos))
    radius = float(np.linalg.norm(ref[:, :3, 3] - _focus(ref), axis=-1).mean())
    spread = float(np.sqrt(((ref[:, :3, 3] - ref[:, :3, 3].mean(axis=0)) ** 2).sum(axis=-1).mean()))
    return {
        "views": len(est),
        "rotation_error_deg": {"mean": float(rot_err.mean()), "max": float(rot_err.max())},
        "centre_error": {"mean": float(centre_err.mean()), "max": float(centre_err.max())},
        "orbit_radius": radius,
        "spread": spread,
        "centre_error_of_radius_pct": {"mean": 100 * float(centre_err.mean()) / radius, "max": 100 * float(centre_err.max()) / radius},
        "centre_error_of_spread_pct": {"mean": 100 * float(centre_err.mean()) / spread, "max": 100 * float(centre_err.max()) / spread},
        "similarity_scale": scale,
    }


def _stem(path: str) -> str:
    return Path(path).stem if Path(path).suffix.lower() in (".png", ".jpg", ".jpeg") else Path(path).name


def read_poses(path: Path) -> dict[str, np.ndarray]:
    """{file stem: OpenGL camera-to-world 4x4} of a Blender / instant-ngp json or an LLFF folder."""
    path = Path(path)
    if path.is_dir():
        for name in ("transforms.json", "transforms_train.json"):
            if (path / name).is_file():
                return read_poses(path / name)
        if (path / "poses_bounds.npy").is_file():
            return _llff_poses(path)
        raise DatasetError(f"{path}: no transforms.json, transforms_train.json or poses_bounds.npy")
    data = json.loads(path.read_text())
    return {_stem(f["file_path"]): np.array(f["transform_matrix"], np.float64) for f in data["frames"]}


def _llff_poses(folder: Path) -> dict[str, np.ndarray]:
    """poses_bounds.npy rows are 3x5 [R | t | hwf] with R's columns (down, right, back)."""
    raw = np.load(folder / "poses_bounds.npy")[:, :15].reshape(-1, 3, 5)
    images = sorted(
        p for p in next(f for f in [folder / "images", *sorted(folder.glob("images_*"))] if f.is_dir()).iterdir()
        if p.suffix.lower() in (".png", ".jpg", ".jpeg")
    )  # fmt: skip
    if len(images) != len(raw):
        raise DatasetError(f"{folder}: {len(raw)} poses but {len(images)} images")
    out = {}
    for p, m in zip(images, raw):
        c2w = np.eye(4)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = m[:, 1], -m[:, 0], m[:, 2], m[:, 3]
        out[p.stem] = c2w
    return out


def compare(scene: Path, reference: Path) -> dict:
    """Pose errors of SCENE/transforms.json against `reference` over the views both have."""
    est, ref = read_poses(Path(scene) / "transforms.json"), read_poses(reference)
    common = sorted(set(est) & set(ref))
    if len(common) < 3:
        raise DatasetError(f"{scene} and {reference} share {len(common)} views by name; need 3")
    result = pose_errors(np.stack([est[k] for k in common]), np.stack([ref[k] for k in common]))
    result["reference_views"] = len(ref)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ngpkit.process.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("scene", type=Path, help="processed scene (holding transforms.json)")
    parser.add_argument("reference", type=Path, help="Blender/instant-ngp json or folder, or LLFF folder")
    args = parser.parse_args(argv)
    result = compare(args.scene, args.reference)
    print(json.dumps(result, indent=2))
    return 0 if math.isfinite(result["rotation_error_deg"]["mean"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
