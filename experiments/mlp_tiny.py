"""The tiny MLP regression experiment: the training system's smallest end-to-end run (tests)."""

from tau0_jax.configs import ExperimentConfig, MeshConfig, MLPConfig, OptimizerConfig, SyntheticDataConfig, TrainConfig


def config() -> ExperimentConfig:
    return ExperimentConfig(
        name="mlp_tiny",
        model=MLPConfig(features=16, hidden=32),
        data_source="synthetic",
        synthetic=SyntheticDataConfig(seed=0),
        train=TrainConfig(
            steps=20, global_batch=8, run_dir="runs/mlp_tiny", checkpoint_every=5, log_every=1, async_checkpointing=True
        ),
        optimizer=OptimizerConfig(learning_rate=1e-2, warmup_steps=2, schedule="cosine"),
        mesh=MeshConfig(data=1, fsdp=-1, tensor=1),
    )
