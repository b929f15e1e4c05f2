"""The runtime dependability framework: monitors (soft evidence) -> Bayesian-network risk -> behaviour tree.

docs/hazard_analysis.md gives the hazards the network is built from; framework.py is what the mission pilot runs.
"""
from companion.dependability.framework import (DependabilityConfig, DependabilityError, Dependability,  # noqa: F401
                                               Tick, framework_files, load_framework, missing_files)
