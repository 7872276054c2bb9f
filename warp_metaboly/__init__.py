"""warp_metaboly: batched simulation of euglenid metaboly in capillaries (SI Note 5)."""
__version__ = "0.2.0"
