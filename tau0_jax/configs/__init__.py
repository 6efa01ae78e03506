"""Every config of the project, in one package: frozen dataclasses with named presets.

Presets are classmethods (`WanConfig.tiny()`, `VAMConfig.tau0_5p5b()`, ...). Every CLI
takes `--set model.video.num_layers=2`: the dotted path walks nested configs and the value
is parsed by the field's declared type (`base.apply_overrides`).

    base        the machinery: `register`, overrides, `to_dict` / `from_dict`, ConfigError
    models      WanConfig, VAEConfig, ActionConfig, VAMConfig, RewardHeadConfig, ACVSConfig, MLPConfig
    data        WindowGeometry (the time geometry of a training window), LoaderConfig,
                RewardLabelConfig (the reward label shape, applied at load time)
    train       MeshConfig, OptimizerConfig, BatchConfig, TrainConfig, ExperimentConfig
    inference   GuidanceConfig, TTCConfig, ScoreInputConfig (`tau0 score-input`), CriticConfig
                (the ranking critic, tau0_jax.inference.critic)
    serve       ServeConfig (`tau0 serve`: the policy server and its request mapping),
                RemotePolicyConfig (its client: `tau0 eval --set variants=remote`)
    commands    the root configs of `tau0 score` (ScoreConfig), `tau0 eval` (EvalConfig),
                `tau0 sim-demos` (SimDemosConfig), `tau0 export-torch` (ExportConfig) and
                `python -m data_pipeline` (IngestConfig,
                BuildConfig, InspectConfig, SyntheticConfig)
    cli         ConfigSurface: `--set`, the `--help` list of fields, old flags as warning
                aliases, the resolved config printed (what every command line uses)

Turning a config into parameters, shardings and abstract shapes happens in one place,
`tau0_jax.models.params` (openpi's config-as-factory pattern). This package imports nothing else
of the project.
"""

from tau0_jax.configs.base import ConfigError, apply_overrides, from_dict, parse_override, register, to_dict
from tau0_jax.configs.commands import (
    BuildConfig,
    EvalConfig,
    ExportConfig,
    IngestConfig,
    InspectConfig,
    ScoreConfig,
    SimDemosConfig,
    SimSceneConfig,
    SliceConfig,
    SyntheticConfig,
)
from tau0_jax.configs.data import LoaderConfig, RewardLabelConfig, WindowGeometry
from tau0_jax.configs.inference import CriticConfig, GuidanceConfig, ScoreInputConfig, TTCConfig
from tau0_jax.configs.models import (
    WAN22_LATENTS_MEAN,
    WAN22_LATENTS_STD,
    ActionConfig,
    ACVSConfig,
    MLPConfig,
    RewardHeadConfig,
    TimeSamplerConfig,
    VAEConfig,
    VAMConfig,
    WanConfig,
)
from tau0_jax.configs.serve import RemotePolicyConfig, ServeConfig
from tau0_jax.configs.train import (
    NO_DECAY_PATTERNS,
    BatchConfig,
    ExperimentConfig,
    MeshConfig,
    MeshError,
    OptimizerConfig,
    SyntheticDataConfig,
    TrainConfig,
)

__all__ = [
    "NO_DECAY_PATTERNS",
    "WAN22_LATENTS_MEAN",
    "WAN22_LATENTS_STD",
    "ACVSConfig",
    "ActionConfig",
    "BatchConfig",
    "BuildConfig",
    "ConfigError",
    "CriticConfig",
    "EvalConfig",
    "ExperimentConfig",
    "ExportConfig",
    "GuidanceConfig",
    "IngestConfig",
    "InspectConfig",
    "LoaderConfig",
    "MLPConfig",
    "MeshConfig",
    "MeshError",
    "OptimizerConfig",
    "RemotePolicyConfig",
    "RewardHeadConfig",
    "RewardLabelConfig",
    "ScoreConfig",
    "ScoreInputConfig",
    "ServeConfig",
    "SimDemosConfig",
    "SimSceneConfig",
    "SliceConfig",
    "SyntheticConfig",
    "SyntheticDataConfig",
    "TTCConfig",
    "TimeSamplerConfig",
    "TrainConfig",
    "VAEConfig",
    "VAMConfig",
    "WanConfig",
    "WindowGeometry",
    "apply_overrides",
    "from_dict",
    "parse_override",
    "register",
    "to_dict",
]
