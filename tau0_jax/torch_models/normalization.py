"""Action/state normalisation on the robot, from the statistics stored in tau0_config.json.

Training normalised every unified action/state vector (tau0_jax.base.schema, 37 dims) per
embodiment as the loader does (data_pipeline.loader, `normalization` mode):

    x_n = (x − shift) / scale,   mean_std: shift = mean, scale = std + eps
                                 quantile: shift = (q01 + q99)/2, scale = (q99 − q01)/2 + eps

so the robot normalises its state before the model and de-normalises the sampled actions
after it. All arithmetic in float32, as the loader's.

    norm = Normalizer.from_export("export_dir", "franka_dual")
    ctx = Context(context_latents, text, norm.normalize(state, "state"), state_mask, view_mask, action_mask)
    actions = norm.unnormalize(model.sample_actions(ctx, action_noise, future_noise), "action")
"""

from __future__ import annotations

from pathlib import Path

import torch

from tau0_jax.torch_models.layout import ExportFormatError, read_config

__all__ = ["Normalizer"]


class Normalizer:
    """Per-dimension (shift, scale) of one embodiment's actions and state."""

    def __init__(self, normalization: dict | None, embodiment: str, where: str = "tau0_config.json"):
        if not normalization:
            raise ExportFormatError(
                f"{where}: no normalisation statistics (the model was trained on data "
                "that was not normalised, e.g. synthetic batches)"
            )
        mode, eps = normalization["mode"], float(normalization["eps"])
        tables = normalization["stats"]["stats"]["embodiments"]
        if embodiment not in tables:
            raise ExportFormatError(f"{where}: no statistics for embodiment {embodiment!r}; known: {sorted(tables)}")
        if mode not in ("mean_std", "quantile"):
            raise ExportFormatError(f"{where}: unknown normalisation mode {mode!r}")
        self.mode, self.embodiment = mode, embodiment
        self.tables: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        for kind in ("action", "state"):
            s = {
                k: torch.tensor(v, dtype=torch.float32)
                for k, v in tables[embodiment][kind].items()
                if k in ("mean", "std", "q01", "q99")
            }
            if mode == "mean_std":
                shift, scale = s["mean"], s["std"] + eps
            else:
                shift, scale = (s["q01"] + s["q99"]) / 2, (s["q99"] - s["q01"]) / 2 + eps
            self.tables[kind] = (shift, scale)

    @classmethod
    def from_export(cls, path: str | Path, embodiment: str) -> Normalizer:
        return cls(read_config(path).get("normalization"), embodiment, str(Path(path) / "tau0_config.json"))

    def _table(self, kind: str, x: torch.Tensor):
        if kind not in self.tables:
            raise ValueError(f"kind must be 'action' or 'state', got {kind!r}")
        shift, scale = self.tables[kind]
        if x.shape[-1] != shift.shape[0]:
            raise ValueError(
                f"{kind} has {x.shape[-1]} dims (shape {tuple(x.shape)}); the statistics have "
                f"{shift.shape[0]} (the unified vector of tau0_jax.base.schema)"
            )
        return shift.to(x.device), scale.to(x.device)

    def normalize(self, x: torch.Tensor, kind: str) -> torch.Tensor:
        """x [..., 37] in robot units -> model units."""
        shift, scale = self._table(kind, x)
        return (x.float() - shift) / scale

    def unnormalize(self, x: torch.Tensor, kind: str) -> torch.Tensor:
        """x [..., 37] in model units -> robot units."""
        shift, scale = self._table(kind, x)
        return x.float() * scale + shift
