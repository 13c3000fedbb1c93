"""Campaigns (`hil campaign`): plans x seeds x variants as Ray tasks, and their report.
May import hil.plans, hil.bench and the rooms below them; Ray only inside the runner (cluster.py
drives Ray's CLI: a cluster of several nodes on this machine, for tests and benchmarks)."""
