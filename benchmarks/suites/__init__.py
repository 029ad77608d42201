"""Benchmark suites: each module defines ``run(ctx: benchmarks._common.Context)``."""
