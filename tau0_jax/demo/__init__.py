"""`make demo`: the whole job end to end on the 2-device CPU mesh, through the real CLIs.

    python -m tau0_jax.demo [--out runs/demo] [--quick] [--force] [--only STAGE[,STAGE]] [--list]

Stages (the table `STAGES` below; each is one or two subprocesses, printed live):

    corpus        python -m data_pipeline synthetic     SYNTHETIC MCAP (ROS 2 + Foxglove) + MP4 logs
    ingest        python -m data_pipeline ingest        raw logs -> episode files
    shards        python -m data_pipeline build         tiny Wan VAE + hash text -> ArrayRecord shards
    train         tau0 train, side by side:             tau0_jax.demo.configs:vam_tiny_demo (SIGTERM half-way,
                                                        then resumed) + tau0_jax.demo.configs:acvs_tiny_demo
    score-input   python -m tau0_jax.demo --step ...    held-out windows + candidates (inference.score_shards)
    score         tau0 score                            RCS + ACVS value per candidate -> scores.parquet
    ttc           python -m tau0_jax.demo --step ...    select_action (RCS -> γ -> ACVS -> LAR)
    export        tau0 export-torch                     PyTorch exports of both models
    export-check  python -m tau0_jax.demo --step ...    PyTorch vs JAX on held-out inputs
    report        python -m tau0_jax.demo --step ...    REPORT.md + PNG plots (tau0_jax.demo.report)

Re-running reuses what is done: a stage is skipped when its completion record
(`<out>/.demo/<stage>.json`) and its outputs exist; `--force` redoes the stages that run
(their outputs are removed first), and once a stage is redone every later stage is redone
too. `--only a,b` runs just those stages (skipping the done ones unless --force).
`--quick` is the reduced demo the CI test runs (fewer episodes and steps, same stages).
Measured on the shared 2-core machine: full 4.7 min (load average ~4) to 6.8 min (~8).

Every subprocess runs on CPU with 2 host devices (JAX_PLATFORMS / XLA_FLAGS are set
before JAX is imported, here and in the children). Stage output goes to the terminal as it
happens and to `<out>/logs/<stage>.log`.

The package: `records` (sizes, completion records, the CPU environment: what the others
share), `stages` (the stage table and its runner), `steps` (the in-process steps),
`report` (REPORT.md and its plots), `cli` (the command line; `__main__` runs it).
"""
