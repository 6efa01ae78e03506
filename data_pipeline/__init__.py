"""Data pipeline: ingest raw logs, label, encode, shard, and load with grain.

Raw -> shards (into the episode schema of `tau0_jax.base.schema`): `topic_maps` (per-embodiment
YAML maps), `mcap_write` (ROS 2 / Foxglove MCAP writer), `lerobot` (LeRobot v2.1 / v3.0),
`ingest` (MCAP -> episodes, resampled onto the control clock), `ego` (MP4 + sidecar),
`labels` (dense rewards, paper §5.3), `text` (umT5 / hash encoders, content-hash cache),
`encode` (streaming causal VAE encode), `shards` (ArrayRecord format + reader API), `stats`,
`episode_files`, `pipeline` + `__main__` (`python -m data_pipeline ingest|build|finalize|inspect`),
`synthetic` (clearly-labelled procedural scenes for tests and the demo).

Shards -> batches: `loader` (window geometry: `tau0_jax.configs.WindowGeometry`; the batch
contract and supervision masks are `tau0_jax.base.fields` and `tau0_jax.base.masks`).
"""
