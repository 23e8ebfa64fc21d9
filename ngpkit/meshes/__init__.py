"""Triangle meshes in and out: reading with clear errors, exact signed distance and surface
samples (`sdf`), marching cubes and atomic PLY / OBJ files (`marching`), mesh comparisons
(`compare`: Chamfer distance, watertightness) and connected pieces (`pieces`: dropping
floaters). Used by the SDF task and by export."""
