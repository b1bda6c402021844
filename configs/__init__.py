"""The shipped experiment configs (``alfsum_jax.configs`` once installed): ``--config t5:...``."""
