"""Layer ``sim``. The simulated platoon: plants, humans, the closed loop, metrics and timing.

It imports only from its own and lower layers (tests/test_layers.py)."""
