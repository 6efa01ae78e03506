"""PyTorch out: a trained JAX checkpoint written as the directory `tau0_jax.torch_models` loads."""
