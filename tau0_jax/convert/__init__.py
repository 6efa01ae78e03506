"""tau0_jax.convert"""
