"""Layer ``control``. The controllers: the (GP-)MPC, its QP formulations and solvers, the HV
predictor.

It imports only from its own and lower layers (tests/test_layers.py)."""
