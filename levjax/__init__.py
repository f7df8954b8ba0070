"""levjax: robust learning from demonstrations of mixed, unlabelled quality, in JAX."""

__version__ = "0.1.0"
