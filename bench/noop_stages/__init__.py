"""Trivial stages for the engine benchmarks (bench/noop_rerun.py, bench/scale.py)."""
