"""Layer ``models``. Models fitted on the logs: ARX, transfer-function identification, GP
corrections, car-following baselines, conformal scores, model evaluation.

It imports only from its own and lower layers (tests/test_layers.py)."""
