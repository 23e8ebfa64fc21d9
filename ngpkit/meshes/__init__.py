"""Triangle meshes in and out: reading with clear errors, exact signed distance and surface
samples (`sdf`), marching cubes and atomic PLY / OBJ files (`marching`), and mesh comparisons
(`compare`: Chamfer distance, watertightness). Used by the SDF task and by export."""
