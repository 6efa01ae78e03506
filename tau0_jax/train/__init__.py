"""tau0_jax.train: sharded training of VAM and ACVS (and the tiny MLP), the same code for every
model kind (tau0_jax.tasks.registry).

experiment.py  load_experiment: an experiments/<name>.py file -> ExperimentConfig (+ overrides)
optimizer.py   AdamW + warmup/cosine + clipping; no decay / freezing by parameter path
state.py       TrainState pytree; sharded init (eval_shape -> logical rules -> jit out_shardings)
step.py        make_train_step(cfg, mesh): micro-batch scan, non-finite skip, donation
data.py        synthetic source and the grain loader behind one checkpointable protocol
checkpoint.py  orbax CheckpointManager of params, optimiser, loader state, config, stats
metrics.py     stdout / JSONL / TensorBoard / tqdm
loop.py        train(cfg): resume, loop, preemption
plan.py        AOT compile for N devices: per-device memory and FLOPs (`tau0 plan`)
"""
