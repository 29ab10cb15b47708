"""The parts of benchmarks/faults.py: one module per kind of fault (c1, sessions, motions, live)."""
