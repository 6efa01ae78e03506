"""`Context`: what a model conditions on for B queries, as one typed struct.

The loader's batches, the policy's decisions and the scorer's inputs are all turned into
one `Context` (`Context.from_batch` for a batch of the `fields` contract), and the
samplers, RCS, ACVS rollouts and test-time computation read their conditioning from it
instead of taking its fields one by one. It is a NamedTuple, so it is a pytree of whatever
arrays it holds (NumPy, JAX or torch) and `None` fields are absent, and this module imports
nothing but the standard library.

    context_latents [B, n_context, H, V·W, C]  clean latents: memory frames + the current one
                                               (torch models: [B, C, n_context, H, V·W])
    text            [B, L, text_dim]           the padded instruction embedding
    state           [B, S]                     the normalised unified state vector
    state_mask      [B, S]                     1 on the state dims this embodiment has
    view_mask       [B, V] or None             1 on the views present (None: every view)
    action_mask     [B, H_a, A] or None        1 on the action dims this embodiment has
    text_mask       [B, L] or None             1 on the real text tokens
    embodiment      [B] int or None            the embodiment id of each query
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

__all__ = ["Context"]


class Context(NamedTuple):
    """What VAM (and ACVS's context side) conditions on for B queries; see the module doc."""

    context_latents: Any
    text: Any
    state: Any
    state_mask: Any
    view_mask: Any = None
    action_mask: Any = None
    text_mask: Any = None
    embodiment: Any = None

    @property
    def batch_size(self) -> int:
        return int(self.context_latents.shape[0])

    @classmethod
    def from_batch(cls, batch: Mapping[str, Any], n_context: int) -> Context:
        """The conditioning of a batch of the `fields` contract: its first `n_context` latent
        frames, text, state and masks (the action mask is the mask of the observed actions)."""
        missing = [k for k in ("latents", "text", "state", "state_mask") if k not in batch]
        if missing:
            raise KeyError(f"a batch needs the fields {missing} to give a Context (it has {sorted(batch)})")
        return cls(
            context_latents=batch["latents"][:, :n_context],
            text=batch["text"],
            state=batch["state"],
            state_mask=batch["state_mask"],
            view_mask=batch.get("view_mask"),
            action_mask=batch.get("action_mask"),
            text_mask=batch.get("text_mask"),
            embodiment=batch.get("embodiment"),
        )
