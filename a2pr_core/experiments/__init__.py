"""Experiment suites that reproduce the paper's claims on a2pr's own datasets: their
definitions (data), a resumable runner, and the report (statistics, figures, RESULTS.md)."""
