"""tau0_jax.train"""
