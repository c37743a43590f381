"""Layer ``core``. The shared records at the bottom: the artifact contract and layout, the config,
provenance, small utilities.

It imports only from its own and lower layers (tests/test_layers.py)."""
