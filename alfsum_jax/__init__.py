"""alfsum_jax: summarize a virtual robot's past actions in natural language (JAX/Flax)."""

__version__ = "0.1.0"
