"""jaxsusp's benchmarks: ``python3 -m benchmarks <subcommand>`` from the repository root (see README.md).

Nothing is imported here: a benchmark sets the host device count before jax is imported.
"""
