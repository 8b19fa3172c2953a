"""Scripts that run the O2P2 method to make the paper's tables and figures (python -m experiments.NAME)."""
