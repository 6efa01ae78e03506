"""What a trained VAM expects from pixels: the `PolicySpec` of a checkpoint.

Everything the deployment side has to reproduce from training, gathered in one JSON-able
record (stored in a policy export's tau0_config.json under "policy"):

| field | from | meaning |
|---|---|---|
| `views` | the loader's layout (`LoaderConfig.views` or the shard sets' union) | canvas order of the cameras |
| `latent_shape` | index.json | (h, w, z) per view; images are resized to (16h, 16w) as the build did |
| `geometry` | the experiment's `LoaderConfig.geometry` | memory/current/future latents, H_a, clocks |
| `text_len`, `text_dim` | `LoaderConfig.text_len`, index.json texts | instruction padding |
| `normalization`, `stats` | `LoaderConfig.normalization`, the checkpoint's `stats` item | action/state normalisation |
| `encoder`, `text_encoder` | the shard sets' build record (index.json "build") | what encoded video and text |
| `embodiments` | index.json episodes | per action-supervised embodiment: video_fps, control_hz, camera sets |
| `texts` | index.json texts | instruction -> text_id of the embeddings the shards hold |

`spec_from_checkpoint(run)` reads the experiment config and statistics from the checkpoint
and the rest from the shard sets the run trained on (`LoaderConfig.shard_dirs`, or the
`shard_dirs=` given, e.g. a copy on the robot). A run trained on synthetic batches has none
of this and is refused.

`heldout_loader_config(spec, shard_dirs)` reads other (held-out) shard sets the way the
checkpoint's training read its own: what γ calibration and `tau0 score-input` read.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import orbax.checkpoint as ocp
from etils import epath

from data_pipeline.loader import Loader
from data_pipeline.shards import ShardSet
from tau0_jax.base.masks import SOURCE_RULES
from tau0_jax.base.schema import register_table
from tau0_jax.configs import LoaderConfig, WindowGeometry, from_dict, to_dict
from tau0_jax.inference.checkpoints import step_dir

__all__ = ["PolicySpec", "SpecError", "heldout_loader_config", "read_checkpoint_items", "spec_from_checkpoint"]

SPATIAL = 16  # pixels per latent cell (Wan VAE and pixel-pool alike)


class SpecError(ValueError):
    """A checkpoint (or its shard sets) that does not say how to deploy it; the message says what is missing."""


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    views: tuple[str, ...]
    latent_shape: tuple[int, int, int]
    geometry: WindowGeometry
    text_len: int
    text_dim: int
    normalization: str
    stats: dict  # a stats.json table: {"embodiments": {name: {"action"|"state": {...}}}, ...}
    encoder: str  # data_pipeline.pipeline.make_encoder spec
    text_encoder: str  # data_pipeline.pipeline.make_text_encoder spec
    embodiments: dict[str, dict]  # name -> {"video_fps", "control_hz", "view_sets": [[view, ...], ...]}
    texts: dict[str, str] = dataclasses.field(default_factory=dict)  # instruction -> text_id in the shards
    build: dict = dataclasses.field(default_factory=dict)  # the build record as stored

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) every camera image is resized to before encoding."""
        return SPATIAL * self.latent_shape[0], SPATIAL * self.latent_shape[1]

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["views"], d["latent_shape"] = list(self.views), list(self.latent_shape)
        d["geometry"] = to_dict(self.geometry)
        return d

    @classmethod
    def from_json(cls, d: dict) -> PolicySpec:
        d = dict(d)
        d["views"] = tuple(d["views"])
        d["latent_shape"] = tuple(int(x) for x in d["latent_shape"])
        d["geometry"] = from_dict(d["geometry"])
        return cls(**d)


def read_checkpoint_items(path: str | Path) -> tuple[Path, dict, dict]:
    """(step dir, experiment config dict, stats dict) of a training checkpoint (run dir,
    checkpoints/ dir or step dir): the JSON items only, no params."""
    step = step_dir(Path(path).absolute())
    handler = ocp.JsonCheckpointHandler()
    config = dict(handler.restore(epath.Path(step / "config")))
    stats = dict(handler.restore(epath.Path(step / "stats")) or {}) if (step / "stats").is_dir() else {}
    return step, config, stats


def _build_record(sets: Sequence[ShardSet]) -> dict:
    records = []
    for s in sets:
        rec = s.index.get("build")
        if rec is None:
            raise SpecError(
                f"{s.directory}: index.json has no build record (shards built before build records "
                "existed): pass encoder= and text_encoder= (the specs the shards were built with)"
            )
        records.append(rec)
    for s, rec in zip(sets[1:], records[1:], strict=True):
        if (rec["encoder"], rec["text_encoder"]) != (records[0]["encoder"], records[0]["text_encoder"]):
            raise SpecError(
                f"shard sets {sets[0].directory} and {s.directory} were encoded differently "
                f"({records[0]['encoder']}/{records[0]['text_encoder']} vs {rec['encoder']}/{rec['text_encoder']}); "
                "one policy encodes its camera one way"
            )
    return records[0]


def _embodiments(sets: Sequence[ShardSet], views: Sequence[str]) -> dict[str, dict]:
    """Embodiments with VAM action targets (robot / umi episodes), their clocks and camera sets."""
    out: dict[str, dict] = {}
    for s in sets:
        for ep in s.episodes:
            if not SOURCE_RULES[ep.source].action_target:
                continue
            e = out.setdefault(ep.embodiment, {"video_fps": set(), "control_hz": set(), "view_sets": set()})
            e["video_fps"].add(float(ep.video_fps))
            e["control_hz"].add(float(ep.control_hz))
            e["view_sets"].add(tuple(v for v in views if v in ep.views))
    result = {}
    for name, e in sorted(out.items()):
        if len(e["video_fps"]) != 1 or len(e["control_hz"]) != 1:
            raise SpecError(
                f"embodiment {name!r} was trained at several clocks (video_fps {sorted(e['video_fps'])}, "
                f"control_hz {sorted(e['control_hz'])}); a policy runs one"
            )
        result[name] = {
            "video_fps": e["video_fps"].pop(),
            "control_hz": e["control_hz"].pop(),
            "view_sets": [list(v) for v in sorted(e["view_sets"])],
        }
    return result


def spec_from_checkpoint(
    path: str | Path,
    *,
    shard_dirs: Sequence[str] | None = None,
    encoder: str | None = None,
    text_encoder: str | None = None,
) -> PolicySpec:
    """The PolicySpec of a VAM training checkpoint (see the module docstring). `shard_dirs`
    replaces the run's `LoaderConfig.shard_dirs` (the same shard sets elsewhere); `encoder` /
    `text_encoder` replace the build record's specs (e.g. `vae:<dir>` at another path)."""
    step, config, stats = read_checkpoint_items(path)
    if config.get("data_source") != "loader" or not isinstance(config.get("data"), dict):
        raise SpecError(
            f"{step}: the run trained on {config.get('data_source')!r} batches, not on shards: it has no "
            "cameras, encoders or normalisation statistics to deploy with"
        )
    data: LoaderConfig = from_dict(config["data"])
    if shard_dirs is not None:
        data = dataclasses.replace(data, shard_dirs=tuple(str(d) for d in shard_dirs))
    missing = [d for d in data.shard_dirs if not Path(d).is_dir()]
    if missing:
        raise SpecError(
            f"{step}: the shard sets the run trained on are not here: {missing}; pass shard_dirs= "
            "(their index.json/stats.json are enough: the camera set, latent shape, encoders and clocks)"
        )
    register_table(stats.get("embodiments"), f"{step}: stats")  # the checkpoint's embodiment table
    table = stats.get("stats") or {}
    if not table.get("embodiments"):
        raise SpecError(f"{step}: the checkpoint's stats item has no normalisation statistics")
    loader = Loader(dataclasses.replace(data, num_workers=0), process_index=0, process_count=1)
    sets = [ShardSet.open(d) for d in data.shard_dirs]
    try:
        rec: dict[str, Any] = (
            {"encoder": encoder, "text_encoder": text_encoder}
            if encoder is not None and text_encoder is not None
            else _build_record(sets)
        )
        texts = {t["text"]: tid for s in sets for tid, t in s.texts.items()}
        embodiments = _embodiments(sets, loader.layout.views)
    finally:
        for s in sets:
            s.close()
    return PolicySpec(
        views=tuple(loader.layout.views),
        latent_shape=tuple(loader.layout.latent_shape),  # type: ignore[arg-type]  # (h, w, z)
        geometry=data.geometry,
        text_len=data.text_len,
        text_dim=loader.layout.text_dim,
        normalization=data.normalization,
        stats=table,
        encoder=encoder or rec["encoder"],
        text_encoder=text_encoder or rec["text_encoder"],
        embodiments=embodiments,
        texts=texts,
        build=dict(rec),
    )


@contextlib.contextmanager
def heldout_loader_config(
    spec: PolicySpec,
    shard_dirs: Sequence[str],
    *,
    memory_frames: int | None = None,
    weights: tuple[float, ...] = (),
    seed: int = 0,
) -> Iterator[LoaderConfig]:
    """A `LoaderConfig` over `shard_dirs` that reads windows as the checkpoint's training did:
    its normalisation statistics (written to a temporary stats.json that lives as long as
    the `with` block), canvas views, text length, normalisation mode and window geometry, the
    memory extended to `memory_frames` (None: the training geometry's); one epoch, batch 1,
    decoded in this process. `weights` / `seed`: the loader's source mixture and shuffle."""
    geometry = spec.geometry
    if memory_frames is not None:
        geometry = dataclasses.replace(geometry, memory_frames=memory_frames)
    with tempfile.TemporaryDirectory() as tmp:
        stats_path = Path(tmp) / "stats.json"
        stats_path.write_text(json.dumps(spec.stats))
        yield LoaderConfig(
            shard_dirs=tuple(str(d) for d in shard_dirs),
            geometry=geometry,
            weights=tuple(weights),
            global_batch_size=1,
            seed=seed,
            num_epochs=1,
            views=spec.views,
            text_len=spec.text_len,
            normalization=spec.normalization,  # type: ignore[arg-type]  # a PolicySpec holds a valid mode
            stats_path=str(stats_path),
            num_workers=0,
        )
