"""Training, installed as ``ms_visavoid.baselines`` (the repository's baselines/ folder): TD3 (``td3``) and DAgger
(``dagger``), what the two share (``common``: environments, in-training evaluation; ``run_dir``: checkpoints, resume,
the log; ``replay``: buffers), and the export of shipped policies (``export_policy``). Imports only the core
``ms_visavoid`` packages. Scripts: ``python baselines/td3.py`` (``ms-visavoid-train-td3``), ``python baselines/dagger.py``
(``ms-visavoid-dagger``), ``python baselines/export_policy.py`` (``ms-visavoid-export-policy``)."""
