"""`ngp bench paper CLAIM`: the papers' claims measured, each beside the published values
(`values.json`): NeRF's Table 2 (`nerf_ablations`), Instant-NGP's Table 2 (`time_table`), its
Figure 4 (`table_size`) and Figure 6 (`gigapixel`). Every cell of a table is one training run in a
child process (`cells`, `child`), stored when it finishes, so a second invocation runs only what
is missing (docs/paper-claims.md)."""
