"""``kerb tune``: hyperparameter search over the tuned defaults (Optuna)."""
