"""Displacements of the cable springs -> the external wrench at the tip and the tip's motion."""

from estimators.estimator import Estimate, Estimator
from estimators.mechanism import Mechanism, MechanismError, load_mechanism, packaged_mechanisms

__all__ = [
    "Estimate",
    "Estimator",
    "Mechanism",
    "MechanismError",
    "load_mechanism",
    "packaged_mechanisms",
]
