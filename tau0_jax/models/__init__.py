"""Models as pure functions of (config, params, inputs): wan, vae, action_dit, vam, acvs; the
logical-axis sharding rules (`sharding`) and the params factory (`params`) they are built with."""
