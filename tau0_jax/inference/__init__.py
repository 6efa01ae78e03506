"""tau0_jax.inference"""
