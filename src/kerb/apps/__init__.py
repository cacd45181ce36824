"""kerb's applications, built on the library (:mod:`kerb.sim` ... :mod:`kerb.train`): the
command line, the demo, export, the paper's experiments, benchmarks' helpers and the tuned
defaults. Nothing in the library imports this package."""
