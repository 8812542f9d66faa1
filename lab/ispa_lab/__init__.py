"""ispa lab: everything that measures or simulates (evaluation, benchmarks, load
generation, the simulated camera of the localization application).

Imports the serving (``ispa_server``), training (``ispa_train``) and client packages;
none of them imports this one (``make lint`` checks the contracts in pyproject.toml).
"""
