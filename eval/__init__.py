"""Evaluation, comparison, plots and benchmarks: ``python eval/evaluate.py``, ``eval/compare.py``, ``eval/plot.py``,
``eval/bench_*.py``."""
