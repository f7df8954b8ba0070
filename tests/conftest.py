"""Test configuration: float64 on (the library itself never sets it; tests opt in)."""

import jax

jax.config.update("jax_enable_x64", True)
