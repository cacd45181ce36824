"""The paper's experiments and the statistics their reports use."""
