"""Layer ``studies``. The stages that run experiments: closed loop, benchmarks, sensitivity,
scaling, published runs, generalisation, Monte Carlo, safety, prediction coverage.

It imports only from its own and lower layers (tests/test_layers.py)."""
