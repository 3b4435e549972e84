"""Command-line programs: ``python -m experiments.poet|rri|static`` (thin wrappers of runner.py)."""
