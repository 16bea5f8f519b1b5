"""A physics-true bench: solves the mechanism's balance itself and speaks the drivers' wire protocols."""

from simulated_hw.physics import Balance, BenchPhysics

__all__ = ["Balance", "BenchPhysics"]
