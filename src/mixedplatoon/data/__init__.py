"""Layer ``data``. The driver data: ingest of G1.mat, the CSV logs, the data splits, the scenario
profiles.

It imports only from its own and lower layers (tests/test_layers.py)."""
