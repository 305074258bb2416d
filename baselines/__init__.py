"""Training: the TD3 baseline (``baselines.td3``), its replay buffer and run directory, and the export of shipped
policies. Scripts: ``python baselines/td3.py``, ``python baselines/export_policy.py``."""
