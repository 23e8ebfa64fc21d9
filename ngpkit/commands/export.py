"""`ngp export mesh|pointcloud RUN`: geometry from a trained NeRF or Instant-NGP run; `ngp export
nerfstudio|colmap RUN`: its scene for other tools (`ngpkit.commands.export_scene`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ngpkit.commands.common import add_device, open_radiance_run
from ngpkit.commands.export_scene import add_scene_exports


def register(subparsers) -> None:
    p = subparsers.add_parser("export", help="export a mesh, a point cloud or the scene (nerfstudio, COLMAP) of a trained run")
    sub = p.add_subparsers(dest="export_kind", metavar="KIND", required=True)
    m = sub.add_parser("mesh", help="marching-cubes mesh with vertex colours (PLY or OBJ), or textured (GLB or OBJ)")
    m.add_argument("run", type=Path, help="run directory of a NeRF or Instant-NGP run")
    m.add_argument("--data", type=Path, help="another copy of the scene (default: the cameras kept in the run)")
    m.add_argument("--out", type=Path, required=True,
                   help="FILE.ply or FILE.obj (required), in the dataset's frame; with --texture FILE.glb (+Y up) "
                        "or FILE.obj (with FILE.mtl and FILE.png beside it)")
    m.add_argument("--res", type=int, default=256, help="marching-cubes grid points per axis (default 256)")
    m.add_argument("--threshold", type=float, default=10.0, help="density iso-level (default 10)")
    m.add_argument("--min-piece", type=float, default=0.01,
                   help="drop floaters: pieces with fewer faces than this fraction of the largest (default 0.01; "
                        "0 keeps all)")
    m.add_argument("--faces", type=int, help="decimate the mesh to about this many faces (quadric error; with "
                        "--texture the default is 50,000, as nerfstudio's textured export: unwrapping a "
                        "full marching-cubes surface takes xatlas tens of minutes)")
    m.add_argument("--texture", action="store_true",
                   help="unwrap the mesh into a UV atlas and bake a texture from the field (the colour seen along "
                        "each surface point's normal) instead of vertex colours")
    m.add_argument("--texture-size", type=int, help="texture side in pixels with --texture (default 2048)")
    m.add_argument("--format", choices=("glb", "obj"),
                   help="with --texture: the file kind, given or implied by --out's suffix (an --out without "
                        "one gets it)")
    add_device(m)
    m.set_defaults(func=run_mesh)
    c = sub.add_parser("pointcloud", help="coloured points from rendered depth of training views (PLY)")
    c.add_argument("run", type=Path, help="run directory of a NeRF or Instant-NGP run")
    c.add_argument("--data", type=Path, help="another copy of the scene (default: the cameras kept in the run)")
    c.add_argument("--out", type=Path, required=True, help="FILE.ply (required), in the dataset's frame")
    c.add_argument("--every", type=int, default=10, help="use every K-th training view (default 10)")
    c.add_argument("--min-opacity", type=float, default=0.9, help="keep pixels rendered at least this opaque (default 0.9)")
    add_device(c)
    c.set_defaults(func=run_pointcloud)
    add_scene_exports(sub)


DEFAULT_TEXTURE_SIZE = 2048
# faces a textured mesh is decimated to unless --faces says otherwise: xatlas unwraps 50k faces in
# seconds, a 512^3 marching-cubes surface (about a million) in tens of minutes
DEFAULT_TEXTURE_FACES = 50_000
def run_mesh(args: argparse.Namespace) -> int:
    from ngpkit.errors import NgpError
    from ngpkit.export.geometry import export_mesh, mesh_needs
    from ngpkit.memory import available_bytes, check_needs, format_bytes
    from ngpkit.progress import phase

    if args.format is not None and not args.texture:
        raise NgpError("--format names a textured mesh's file kind: add --texture (a plain mesh's is --out's suffix)")
    if args.texture:
        from ngpkit.export.texture import check_output

        if args.format is not None and not args.out.suffix:
            args.out = args.out.with_suffix(f".{args.format}")
        elif args.format is not None and args.out.suffix.lower() != f".{args.format}":
            raise NgpError(f"--format {args.format} but --out {args.out} is a {args.out.suffix} file: give one of them")
        check_output(args.out, args.texture_size or DEFAULT_TEXTURE_SIZE)
    elif args.texture_size is not None:
        raise NgpError("--texture-size sets the size of a baked texture: add --texture")
    elif args.out.suffix.lower() not in (".ply", ".obj"):
        raise NgpError(f"{args.out}: mesh output must be .ply or .obj (.glb with --texture)")
    if args.faces is not None and args.faces < 4:
        raise NgpError(f"--faces must be at least 4, got {args.faces}")
    if args.res < 2:
        raise NgpError(f"--res must be at least 2, got {args.res}")
    if not 0.0 <= args.min_piece <= 1.0:
        raise NgpError(f"--min-piece is a fraction of the largest piece, in [0, 1]; got {args.min_piece}")
    needs, available = mesh_needs(args.res), available_bytes("cpu")
    check_needs(needs, f"--res {args.res}", "cpu", available, "lower --res (each halving needs 1/8 of the memory)")
    task, _ = open_radiance_run(args.run, args.data, args.device, "export")
    free = "" if available is None else f", {format_bytes(available)} available"
    print(f"--res {args.res}: about {format_bytes(sum(n.bytes for n in needs))} of memory{free}")
    extracting = f"extracting a {args.res}^3 marching-cubes mesh"
    if args.texture:
        from ngpkit.export.geometry import export_textured_mesh

        size = args.texture_size or DEFAULT_TEXTURE_SIZE
        with phase(f"{extracting}, unwrapping it and baking a {size}x{size} texture"):
            files, dropped, faces = export_textured_mesh(task, args.out, args.res, args.threshold, args.min_piece,
                                                         args.faces or DEFAULT_TEXTURE_FACES, size)
        print(f"wrote {', '.join(map(str, files))}: {faces:,} faces, a {size}x{size} texture; {dropped} piece(s) "
              f"smaller than {args.min_piece:g} of the largest dropped (--min-piece)")
        return 0
    with phase(extracting):
        path, dropped = export_mesh(task, args.out, args.res, args.threshold, args.min_piece, args.faces)
    import trimesh

    from ngpkit.meshes.compare import mesh_report

    report = mesh_report(trimesh.load(path, process=False))
    print(f"wrote {path}: {report['vertices']:,} vertices, {report['faces']:,} faces, {report['components']} "
          f"piece(s) kept; {dropped} piece(s) smaller than {args.min_piece:g} of the largest dropped (--min-piece)")
    return 0


def run_pointcloud(args: argparse.Namespace) -> int:
    from ngpkit.export.geometry import export_pointcloud
    from ngpkit.progress import phase

    task, scene = open_radiance_run(args.run, args.data, args.device, "export")
    with phase(f"rendering the depth of every {args.every}th training view"):
        n = export_pointcloud(task, scene.rig(), args.out, args.every, args.min_opacity)
    print(f"wrote {args.out}: {n} points")
    return 0

