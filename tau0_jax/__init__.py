"""tau0-jax: a JAX/Flax reimplementation of the tau0-WM unified video-action world model."""

__version__ = "0.1.0"
