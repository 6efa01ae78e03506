"""What turns models into trainable objectives: flow-matching maths (`flow`), the losses
(`losses`), the batch layouts and synthetic batches (`batches`), analytic FLOP counts
(`flops`) and the one table of model kinds (`registry`) that train, plan, checkpoints and
the exporters look a kind up in."""
