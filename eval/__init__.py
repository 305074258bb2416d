"""Evaluation, comparison, plots and benchmarks, installed as ``ms_visavoid.eval`` (the repository's eval/ folder); may
import ``ms_visavoid.baselines`` and the core. Scripts: ``python eval/evaluate.py`` (``ms-visavoid-evaluate``),
``eval/compare.py`` (``ms-visavoid-compare``), ``eval/plot.py`` (``ms-visavoid-plot``); from a checkout only:
``eval/bench_*.py``, ``eval/label_fit.py``, ``eval/tune_detour.py``."""
