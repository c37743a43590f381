"""Layer ``report``. The top: metric bands, artifact checks and the summary/report.

It imports only from its own and lower layers (tests/test_layers.py)."""
