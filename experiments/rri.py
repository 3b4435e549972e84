"""`python -m experiments.rri`: run RRI (flags: see experiments/runner.py or --help)."""

from experiments.runner import main

if __name__ == "__main__":
    main("rri")
