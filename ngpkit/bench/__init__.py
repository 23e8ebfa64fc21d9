"""Benchmarks: kernel paths side by side (hash grid, marching, MLP, mesh SDF) and whole-method
training curves (`ngp bench`). Timings are medians measured in one process, so ratios hold on a
noisy machine; nothing here runs in the test suite."""
