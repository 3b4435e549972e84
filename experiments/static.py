"""`python -m experiments.static`: run STATIC (flags: see experiments/runner.py or --help)."""

from experiments.runner import main

if __name__ == "__main__":
    main("static")
