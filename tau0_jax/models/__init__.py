"""Models as pure functions of (config, params, inputs): wan, vae, action_dit, vam, acvs."""
