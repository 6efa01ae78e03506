"""`VAMPolicy`: a trained VAM (optionally with ACVS test-time computation) behind the policy API.

    policy = VAMPolicy.from_checkpoint("runs/vam", acvs="runs/acvs", embodiment="franka_dual")
    policy = VAMPolicy.from_export("export/vam_policy")          # PyTorch, no ACVS
    policy.reset("pick up the red block")
    for each control step:  policy.observe(obs)                  # cameras into the video stream
    at a decision:          chunk = policy.infer(obs)            # observe(obs), then decide

One decision (`infer`):

1. observe: each camera image resized to the shard build's size, resampled onto the video
   clock, streamed through the build's causal VAE (`tau0_jax.policy.streaming`);
2. context: the last n latents (n = the longest context VAM or ACVS needs), the first latent
   repeated before the episode start; the canvas of `tau0_jax.base.canvas`; the robot state
   packed into the unified vector (`RobotInterface`) and normalised with the checkpoint's
   statistics; the instruction embedding (cached at `reset`) zero-padded to text_len;
3. sample: N chunks from one cached video pass (action-only, paper §4.3);
4. rcs (N > 1 or an ACVS run): S_RCS of each against the same cache; i* = argmax;
5. TTC (an ACVS run, gate value < γ): ACVS rollouts of every candidate, J = max predicted
   reward, LAR re-query with the best rollout as a clean future (paper §6, Alg. 1 and 2), or
   with TTCConfig.rectify = "select" the argmax-J candidate itself; or, with a ranking
   critic attached (`critic=`, tau0_jax.inference.critic; not in the paper), the candidate
   the critic ranks first (a critic of ACVS's imagined futures, `CriticConfig.inputs =
   "imagined"`, needs the ACVS run: ACVS rolls out every candidate, the critic ranks the rollouts);
6. the chosen chunk un-normalised and unpacked into the robot's own action vector.

`ActionChunk.actions[i]` is the action of the control step at `record["chunk_start_s"] +
i / control_hz`: the chunk starts at the time of the current latent's last video frame,
as in training (`WindowGeometry.action_start`); `record["lag_s"]` is how long before the
observation that was.

Noise (`noises(key)`, key = (`seed`, episode, decision)) is drawn from NumPy, so the JAX and
PyTorch policies with one seed return the same chunk. The key seeds independent streams
(NumPy `SeedSequence` spawn keys): the future noise, one stream per candidate's action noise,
the RCS times and noise, the ACVS / LAR seed. No draw depends on N: candidate 0 of N
proposals has the plain (N = 1) sample's noises bit for bit, and every N scores with the
same RCS re-noising.

The record of a decision (`ActionChunk.record`), besides timings and clocks:

| key | content |
|---|---|
| `branch` | "sample" (N = 1), "rcs" (the RCS pick), "lar" (ACVS + LAR ran), "acvs-select" (argmax J run), "critic" |
| `candidates` | [N, H_a, 37] the proposals in model units (normalised unified vectors) |
| `candidate_actions` | [N, H_a, D_robot] the proposals in robot units: what each would execute |
| `scores`, `best` | S_RCS [N] (None without RCS) and the RCS pick argmax S_RCS before LAR (0 without scores) |
| `gate_value` | what γ was compared with (`ttc.gate_value` of TTCConfig.gate; None without RCS) |
| `J`, `rewards`, `chosen_rollout` | on "lar": ACVS J [N], predicted rewards [N, H_a], argmax J |
| `lar_actions` | on "lar": the LAR chunk [H_a, D_robot] in robot units (the chunk returned) |
| `critic_scores`, `critic_best` | on "critic": its scores [N] and pick (an imagined-future critic: `J`, `rewards`) |
| `unified_actions` | [H_a, 37] the returned chunk, un-normalised unified vector |

γ: `calibrate_gamma(heldout_shards, quantile)` runs steps 3–4 on held-out windows (normalised
with the checkpoint's statistics) and sets γ to the `quantile` of their gate values
(`ttc.calibrate_gamma`); about that fraction of such decisions then takes ACVS + LAR.
`gamma_calibration` records how (None while γ was not calibrated).

Compilation: the JAX stages compile on their first call (the first decision; ACVS + LAR on
the first decision below γ); `compiled_programs()` counts the programs compiled so far, so
a caller can tell a decision that compiled from a warm one.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from data_pipeline.loader import Loader
from data_pipeline.pipeline import make_text_encoder
from data_pipeline.shards import ShardSet
from tau0_jax.base import canvas
from tau0_jax.base.context import Context
from tau0_jax.base.fields import SOURCES
from tau0_jax.base.masks import SOURCE_RULES
from tau0_jax.base.schema import EMBODIMENT_ID, register_table
from tau0_jax.configs import MeshConfig, TTCConfig, from_dict
from tau0_jax.inference import guidance as guidance_lib
from tau0_jax.inference import rcs
from tau0_jax.inference import ttc as ttc_lib
from tau0_jax.inference.checkpoints import load_model
from tau0_jax.inference.critic import Critic
from tau0_jax.models import sharding
from tau0_jax.policy.api import ActionChunk, Observation
from tau0_jax.policy.backends import JaxBackend, TorchBackend, decision_context, window_context
from tau0_jax.policy.encoders import TorchVAEStream, make_stream_encoder
from tau0_jax.policy.robot import RobotInterface, UnknownEmbodimentError
from tau0_jax.policy.spec import (
    PolicySpec,
    SpecError,
    heldout_loader_config,
    read_checkpoint_items,
    spec_from_checkpoint,
)
from tau0_jax.policy.streaming import FrameClock, LatentStream, prepare_image

__all__ = ["Noises", "PolicyError", "UnknownCameraError", "UnknownEmbodimentError", "VAMPolicy"]


class PolicyError(ValueError):
    """A policy that cannot be built or cannot decide as asked; the message says why."""


class UnknownCameraError(PolicyError):
    """A camera (or camera set) the checkpoint did not train on."""


class Noises(NamedTuple):
    """The random numbers of one decision (`VAMPolicy.noises`)."""

    action: np.ndarray  # [N, H_a, A]: candidate i's initial action noise (stream ACTION, i)
    future: np.ndarray  # [H_v, h, V·w, z]: the pure-noise future of the video pass
    u: np.ndarray  # [K]: the RCS re-noising times
    eps: np.ndarray  # [K, H_a, A]: the RCS re-noising noise, shared by the candidates
    seed: int  # the ACVS rollouts' key (seed) and the LAR query's (seed + 1)


# a decision's independent noise streams (NumPy SeedSequence spawn keys (stream, index))
_FUTURE, _ACTION, _RCS, _ROLLOUT = range(4)


def _stream(key: Sequence[int], stream: int, index: int = 0) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(k) for k in key], spawn_key=(stream, index)))


def _timed(timings: dict, name: str, fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
    return out


def _check_contrast(ttc: TTCConfig, vam_cfg, source) -> None:
    """TTCConfig.rcs_contrast needs a field the model trained (tau0_jax.inference.rcs.check_contrast)."""
    try:
        rcs.check_contrast(vam_cfg, ttc.rcs_contrast)
    except ValueError as e:
        raise PolicyError(f"{source}: TTCConfig.rcs_contrast={ttc.rcs_contrast!r}: {e}") from e


class VAMPolicy:
    """See the module docstring. Build with `from_checkpoint` or `from_export`."""

    def __init__(
        self,
        spec: PolicySpec,
        backend,
        encoder,
        texts,
        *,
        vam_n_context: int,
        action_horizon: int,
        action_dim: int,
        time_cfg,
        embodiment: str | None = None,
        robot: RobotInterface | None = None,
        ttc: TTCConfig | None = None,
        acvs_n_context: int = 0,
        seed: int = 0,
        strict_cameras: bool = True,
        critic: Critic | None = None,
    ):
        """`texts(instruction) -> (embedding [L, D], source)`; see from_checkpoint for the rest."""
        self.spec, self.backend, self.texts = spec, backend, texts
        if embodiment is None:
            if len(spec.embodiments) != 1:
                raise UnknownEmbodimentError(
                    f"the checkpoint trained on embodiments {sorted(spec.embodiments)}: pass embodiment="
                )
            embodiment = next(iter(spec.embodiments))
        if embodiment not in spec.embodiments or embodiment not in spec.stats["embodiments"]:
            raise UnknownEmbodimentError(
                f"the checkpoint did not train on embodiment {embodiment!r} (no action-supervised episodes "
                f"of it in its shard sets); it trained on {sorted(spec.embodiments)}"
            )
        self.embodiment = embodiment
        self.robot = robot if robot is not None else RobotInterface(embodiment)
        if self.robot.embodiment != embodiment:
            raise PolicyError(f"robot interface is for {self.robot.embodiment!r}, the policy for {embodiment!r}")
        self.ttc = ttc if ttc is not None else TTCConfig(num_candidates=1)
        self.has_acvs = acvs_n_context > 0
        if self.ttc.gamma > float("-inf") and not self.has_acvs and critic is None:
            raise PolicyError(f"gamma={self.ttc.gamma} needs an ACVS run (the branch taken below γ rolls out ACVS)")
        if self.ttc.num_candidates < 1 or self.ttc.rcs_times < 1:
            raise PolicyError(f"TTCConfig needs num_candidates >= 1 and rcs_times >= 1, got {self.ttc}")
        self.critic = critic
        if critic is not None:
            acvs_needed = critic.needs_rollouts  # it ranks ACVS's imagined futures of the proposals
            if self.has_acvs != acvs_needed or self.ttc.num_candidates < 2:
                raise PolicyError(
                    "a ranking critic picks among the proposals: it needs num_candidates >= 2 and "
                    + ("an ACVS run (it ranks ACVS's rollouts)" if acvs_needed else "no ACVS run")
                    + f" (got N = {self.ttc.num_candidates}, γ = {self.ttc.gamma}, "
                    f"ACVS {'attached' if self.has_acvs else 'none'})"
                )
        self.vam_n_context, self.n_keep = vam_n_context, max(vam_n_context, acvs_n_context)
        self.action_horizon, self.action_dim, self.time_cfg = action_horizon, action_dim, time_cfg
        if (action_horizon, action_dim) != (spec.geometry.action_horizon, len(self.robot.mask)):
            raise PolicyError(
                f"the model's action chunk [{action_horizon}, {action_dim}] does not match the data's "
                f"[{spec.geometry.action_horizon}, {len(self.robot.mask)}] (geometry.action_horizon, unified vector)"
            )
        clock = spec.embodiments[embodiment]
        self.video_fps, self.control_hz = float(clock["video_fps"]), float(clock["control_hz"])
        self.view_sets = [tuple(v) for v in clock["view_sets"]]
        self.strict_cameras = strict_cameras
        norm = canvas.norm_table(spec.stats, spec.normalization)[embodiment]
        self.state_norm, self.action_norm = norm["state"], norm["action"]
        self.stream = LatentStream(encoder, keep=self.n_keep)
        self.clock = FrameClock(self.video_fps)
        self.seed = seed
        self.episode = -1
        self.decision = 0
        self.instruction: str | None = None
        self._text: np.ndarray | None = None
        self._text_cache: dict[str, tuple[np.ndarray, str]] = {}
        self._observe_s = {"observe": 0.0, "encode": 0.0}
        self.gamma_calibration: dict[str, Any] | None = None  # set by calibrate_gamma

    @property
    def horizon(self) -> int:
        """H: actions per chunk (the model's action horizon)."""
        return self.action_horizon

    def compiled_programs(self) -> int:
        """JIT programs compiled so far by the decision stages and the video encoder (jit's
        caches, shared by every policy in the process; the PyTorch backend compiles none)."""
        encoder = getattr(self.stream.encoder, "compiled_programs", None)
        return self.backend.compiled_programs() + (encoder() if encoder is not None else 0)

    def clone(self) -> VAMPolicy:
        """A policy of its own episodes on this one's model: the same backend (params on
        the devices, compiled programs), text source and instruction cache, settings (TTC,
        γ and its calibration, seed, cameras), and a forked video stream; nothing observed
        yet, episode counter at the start (its first `reset` is episode 0, so its noise keys
        are a fresh policy's). `tau0 serve` gives each connection one."""
        fork = getattr(self.stream.encoder, "fork", None)
        if fork is None:
            raise PolicyError(
                f"the {type(self.stream.encoder).__name__} video stream cannot be forked (its causal cache lives "
                "in the model): build a second policy instead of a clone"
            )
        twin = VAMPolicy(
            self.spec,
            self.backend,
            fork(),
            self.texts,
            vam_n_context=self.vam_n_context,
            action_horizon=self.action_horizon,
            action_dim=self.action_dim,
            time_cfg=self.time_cfg,
            embodiment=self.embodiment,
            robot=self.robot,
            ttc=self.ttc,
            acvs_n_context=self.n_keep if self.has_acvs else 0,  # n_keep = max(VAM's, ACVS's) context
            seed=self.seed,
            strict_cameras=self.strict_cameras,
            critic=self.critic,
        )
        twin._text_cache = self._text_cache  # a memo of the text source: shared
        twin.gamma_calibration = self.gamma_calibration
        return twin

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_checkpoint(
        cls,
        vam: str | Path,
        *,
        acvs: str | Path | None = None,
        embodiment: str | None = None,
        robot: RobotInterface | None = None,
        ttc: TTCConfig | None = None,
        mesh=None,
        seed: int = 0,
        shard_dirs: Sequence[str] | None = None,
        encoder: str | None = None,
        text_encoder: str | None = None,
        strict_cameras: bool = True,
        critic: str | Path | None = None,
    ) -> VAMPolicy:
        """A JAX policy from a VAM training run (run dir, checkpoints/ or step dir) and
        optionally an ACVS run (then TTC; default `TTCConfig()` with γ = −inf until
        `calibrate_gamma`; without ACVS the default is plain sampling, N = 1) or a ranking
        critic directory (`Critic.save`; then the critic's pick among N proposals, default
        N = 4; a critic of ACVS's imagined futures also needs `acvs`).

        mesh: default all devices on the fsdp axis (params sharded, batch 1 replicated).
        shard_dirs / encoder / text_encoder: see `spec_from_checkpoint`. strict_cameras:
        refuse a camera set the embodiment never had in training (a subset of the canvas
        views is always required)."""
        spec = spec_from_checkpoint(vam, shard_dirs=shard_dirs, encoder=encoder, text_encoder=text_encoder)
        if mesh is None:
            mesh = sharding.make_mesh(MeshConfig(data=1, fsdp=-1, tensor=1))
        kind, vam_cfg, vam_params = load_model(vam, mesh)
        if kind != "vam":
            raise PolicyError(f"{vam}: a {kind!r} checkpoint, not a VAM run")
        acvs_cfg = acvs_params = None
        if acvs is not None:
            kind, acvs_cfg, acvs_params = load_model(acvs, mesh)
            if kind != "acvs":
                raise PolicyError(f"{acvs}: a {kind!r} checkpoint, not an ACVS run")
            _, acvs_config, acvs_stats = read_checkpoint_items(acvs)
            _check_same_data(spec, acvs_config, acvs_stats, str(acvs))
            if ttc is None:
                ttc = TTCConfig()
        if critic is not None and ttc is None:
            ttc = TTCConfig()
        cfg_ttc = ttc if ttc is not None else TTCConfig(num_candidates=1)
        _check_contrast(cfg_ttc, vam_cfg, vam)
        backend = JaxBackend(
            vam_cfg,
            vam_params,
            mesh,
            acvs_cfg=acvs_cfg,
            acvs_params=acvs_params,
            num_steps=cfg_ttc.num_steps,
            shift=cfg_ttc.shift,
            acvs_num_steps=cfg_ttc.acvs_num_steps,
            lar_future_time=cfg_ttc.lar_future_time,
            guidance=cfg_ttc.guidance,
        )
        sets = [ShardSet.open(d) for d in (shard_dirs or _shard_dirs(vam))]
        return cls(
            spec,
            backend,
            make_stream_encoder(spec.encoder, mesh),
            _text_source(spec, sets=sets),
            vam_n_context=vam_cfg.n_context,
            action_horizon=vam_cfg.action.horizon,
            action_dim=vam_cfg.action.action_dim,
            time_cfg=vam_cfg.action.time,
            embodiment=embodiment,
            robot=robot,
            ttc=cfg_ttc,
            acvs_n_context=0 if acvs_cfg is None else acvs_cfg.n_context,
            seed=seed,
            strict_cameras=strict_cameras,
            critic=None if critic is None else Critic.load(critic),
        )

    @classmethod
    def from_export(
        cls,
        directory: str | Path,
        *,
        embodiment: str | None = None,
        robot: RobotInterface | None = None,
        ttc: TTCConfig | None = None,
        acvs: str | Path | None = None,
        seed: int = 0,
        device: str = "cpu",
        text_encoder: str | None = None,
        strict_cameras: bool = True,
    ) -> VAMPolicy:
        """A PyTorch policy from a policy export (`tau0_jax.policy.export_policy`): plain
        sampling (N = 1) or RCS selection among N (`TTCConfig(num_candidates=N)`). ACVS + LAR
        are refused: the exported ACVS (`tau0_jax.torch_models.acvs`) has a forward pass but no
        rollout sampler. `text_encoder` replaces the recorded spec for instructions the export
        has no cached embedding of (e.g. `umt5:<dir>` on this machine)."""
        # torch and the export's model classes load only for a PyTorch policy
        from tau0_jax.torch_models import layout
        from tau0_jax.torch_models.vae import StreamingVAEEncoder
        from tau0_jax.torch_models.vam import Tau0VAM

        directory = Path(directory)
        config = layout.read_config(directory, expected_kind="vam")
        if acvs is not None or (ttc is not None and ttc.gamma > float("-inf")):
            raise PolicyError(
                "ACVS + LAR is not available from a PyTorch export: tau0_jax.torch_models.acvs implements the "
                "ACVS forward pass but no rollout sampler. Use RCS selection (TTCConfig(num_candidates=N), "
                "gamma=-inf) here, or VAMPolicy.from_checkpoint(vam, acvs=...) in JAX"
            )
        if ttc is not None and not ttc.guidance.is_plain:
            raise PolicyError(
                f"guidance {guidance_lib.describe(ttc.guidance)} is not available from a PyTorch export (its "
                "sampler has no guided field): use VAMPolicy.from_checkpoint in JAX, or guidance none"
            )
        if not config.get("policy"):
            raise PolicyError(
                f"{directory / layout.CONFIG_FILE}: no 'policy' section: this export cannot start from pixels "
                "(made by `tau0 export-torch`); export with tau0_jax.policy.export_policy"
            )
        # the export's embodiments, declared ones included (the robot interface reads them)
        exported = config.get("action_schema", {}).get("embodiments", {})
        register_table(
            {k: {x: v[x] for x in v if x != "mask"} for k, v in exported.items()}, str(directory / layout.CONFIG_FILE)
        )
        policy_cfg = dict(config["policy"])
        assets = policy_cfg.pop("assets", {})
        spec = PolicySpec.from_json(policy_cfg)
        if text_encoder is not None:
            spec = dataclasses.replace(spec, text_encoder=text_encoder)
        model_cfg = from_dict(config["model_config"])
        cfg_ttc = ttc if ttc is not None else TTCConfig(num_candidates=1)
        _check_contrast(cfg_ttc, model_cfg, directory)
        model = Tau0VAM.from_pretrained(directory, device=device)
        backend = TorchBackend(model, num_steps=cfg_ttc.num_steps, shift=cfg_ttc.shift, device=device)
        if assets.get("vae"):
            encoder = TorchVAEStream(StreamingVAEEncoder.from_pretrained(directory / assets["vae"], device=device))
        elif spec.encoder.startswith("pixel-pool"):
            encoder = make_stream_encoder(spec.encoder, None)
        else:
            raise PolicyError(f"{directory}: the export has no vae/ directory for encoder {spec.encoder!r}")
        cached = {}
        if assets.get("text_embeddings"):
            tensors = layout.read_tensors(directory / assets["text_embeddings"])
            cached = {tid: t.float().numpy() for tid, t in tensors.items()}
        return cls(
            spec,
            backend,
            encoder,
            _text_source(spec, cached=cached),
            vam_n_context=model_cfg.n_context,
            action_horizon=model_cfg.action.horizon,
            action_dim=model_cfg.action.action_dim,
            time_cfg=model_cfg.action.time,
            embodiment=embodiment,
            robot=robot,
            ttc=cfg_ttc,
            seed=seed,
            strict_cameras=strict_cameras,
        )

    # ------------------------------------------------------------------ the episode

    def reset(self, instruction: str) -> None:
        """Start an episode: clears the video stream and memory, embeds the instruction (cached)."""
        t0 = time.perf_counter()
        if instruction not in self._text_cache:
            self._text_cache[instruction] = self.texts(instruction)
        emb, source = self._text_cache[instruction]
        self._text, _ = canvas.pad_text(emb, self.spec.text_len, self.spec.text_dim)
        self._text_source = source
        self.instruction = instruction
        self.stream.reset()
        self.clock.reset()
        self.episode += 1
        self.decision = 0
        self._reset_s = time.perf_counter() - t0
        self._observe_s = {"observe": 0.0, "encode": 0.0}

    def _check_cameras(self, images: dict) -> None:
        unknown = sorted(set(images) - set(self.spec.views))
        if unknown:
            raise UnknownCameraError(
                f"camera(s) {unknown} are not cameras this checkpoint trained on; its canvas views are "
                f"{list(self.spec.views)} ({self.embodiment} trained with camera sets "
                f"{[list(s) for s in self.view_sets]})"
            )
        got = tuple(v for v in self.spec.views if v in images)
        if not got:
            raise UnknownCameraError(f"an observation needs at least one camera of {list(self.spec.views)}")
        if self.strict_cameras and got not in self.view_sets:
            raise UnknownCameraError(
                f"camera set {list(got)} was never seen in training for {self.embodiment}; it trained with "
                f"{[list(s) for s in self.view_sets]} (strict_cameras=False accepts any subset of "
                f"{list(self.spec.views)}, the missing views entering as zeros with view mask 0)"
            )

    def observe(self, obs: Observation) -> None:
        """Feed one observation's cameras into the video stream (call it on control steps
        between decisions, so every video frame is a real camera frame; `infer` calls it too)."""
        if self.instruction is None:
            raise PolicyError("call reset(instruction) before the first observation")
        t0 = time.perf_counter()
        self._check_cameras(obs.images)
        size = self.spec.image_size
        frames = {v: prepare_image(img, size, v) for v, img in obs.images.items()}
        ready = self.clock.push(obs.timestamp, frames)
        t1 = time.perf_counter()
        self.stream.add(ready)
        self._observe_s["observe"] += t1 - t0
        self._observe_s["encode"] += time.perf_counter() - t1

    # ------------------------------------------------------------------ one decision

    def _inputs(self, obs: Observation) -> tuple[Context, list[int]]:
        latents, idx = self.stream.context(self.n_keep)
        h, w, z = self.spec.latent_shape
        stacked = {v: np.stack([lat[v] for lat in latents]) for v in latents[0]}
        ctx, present = canvas.assemble_canvas(stacked, self.spec.views, (self.n_keep, h, w, z))
        state, state_mask = self.robot.pack_state(obs.state)
        state = np.where(state_mask > 0, canvas.normalize(state, *self.state_norm), 0.0).astype(np.float32)
        action_mask = np.broadcast_to(self.robot.mask, (self.action_horizon, self.action_dim)).astype(np.float32)
        assert self._text is not None
        return (
            decision_context(
                context_latents=ctx,
                text=self._text,
                state=state,
                state_mask=state_mask,
                view_mask=present.astype(np.float32),
                action_mask=action_mask,
            ),
            idx,
        )

    def noises(self, key: Sequence[int]) -> Noises:
        """The noises of the decision with `key` (module docstring): a decision's key is
        (seed, episode, decision), a γ-calibration window's (seed, window)."""
        N, K, H, A = self.ttc.num_candidates, self.ttc.rcs_times, self.action_horizon, self.action_dim
        h, w, z = self.spec.latent_shape
        future_shape = (self.spec.geometry.future_frames, h, len(self.spec.views) * w, z)
        future = _stream(key, _FUTURE).standard_normal(future_shape).astype(np.float32)
        action = np.stack([_stream(key, _ACTION, i).standard_normal((H, A)) for i in range(N)]).astype(np.float32)
        rng = _stream(key, _RCS)
        k = np.arange(K)
        grid = self.ttc.rcs_grid
        if grid == "stratified":
            q = (k + rng.uniform(size=K)) / K
        elif grid == "midpoint":
            q = (k + 0.5) / K
        elif grid == "iid":
            q = rng.uniform(size=K)
        else:
            raise PolicyError(f"TTCConfig.rcs_grid {grid!r} is not one of {rcs.GRIDS}")
        u = np.asarray(rcs.time_quantile(q.astype(np.float32), self.time_cfg), np.float32)
        eps = rng.standard_normal((K, H, A)).astype(np.float32)
        return Noises(action, future, u, eps, int(_stream(key, _ROLLOUT).integers(2**31)))

    def _propose_and_score(self, inp: Context, noises: Noises, timings: dict):
        candidates, cache = _timed(timings, "sample", self.backend.propose, inp, noises.action, noises.future)
        scores = None
        if self.ttc.num_candidates > 1 or self.has_acvs:
            scores = _timed(timings, "rcs", self._score, cache, inp, candidates, noises)
        return candidates, scores

    def _score(self, cache, inp: Context, candidates: np.ndarray, noises: Noises) -> np.ndarray:
        """S_RCS [N] with this policy's estimator (TTCConfig.rcs_weighting, rcs_contrast and
        rcs_scale, tau0_jax.inference.rcs)."""
        weights = np.asarray(rcs.time_weights(noises.u, self.ttc.rcs_weighting), np.float32)
        s = self.backend.score(cache, inp, candidates, noises.u, noises.eps, weights, self.ttc.rcs_contrast)
        mask = None if inp.action_mask is None else np.asarray(inp.action_mask)
        return rcs.rescaled(s, np.asarray(candidates), mask, self.ttc.rcs_scale)

    def _to_robot(self, chunk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Model-unit chunks [..., H_a, 37] -> (un-normalised unified [..., H_a, 37] float32, zero off
        the embodiment's dims; the robot's own actions [..., H_a, D_robot])."""
        unified = np.where(self.robot.mask > 0, canvas.unnormalize(chunk, *self.action_norm), 0.0).astype(np.float32)
        return unified, self.robot.unpack_actions(unified)

    def infer(self, obs: Observation) -> ActionChunk:
        """One decision (module docstring): the chunk [H_a, D_robot] in the robot's action space."""
        t0 = time.perf_counter()
        self._observe_s = {"observe": 0.0, "encode": 0.0}
        self.observe(obs)
        timings = dict(self._observe_s)
        inp, idx = _timed(timings, "context", self._inputs, obs)
        noises = self.noises((self.seed, self.episode, self.decision))
        candidates, scores = self._propose_and_score(inp, noises, timings)
        best = 0 if scores is None else ttc_lib.rcs_pick(scores, self.ttc.rcs_pick)
        gate = None if scores is None else ttc_lib.gate_value(scores, self.ttc.gate, candidates, inp.action_mask)
        chosen, branch = candidates[best], ("sample" if scores is None else "rcs")
        record: dict[str, Any] = {}
        # a critic decides every time with γ = −inf, only below γ otherwise (the gate, as ACVS's)
        gated_out = gate is not None and self.ttc.gamma > float("-inf") and gate >= float(self.ttc.gamma)
        critic_turn = self.critic is not None and not gated_out
        if critic_turn:
            assert self.critic is not None
            assert self.instruction is not None  # reset() came first (_inputs checks it)
            futures = None
            if self.critic.needs_rollouts:
                assert isinstance(self.backend, JaxBackend)
                futures, rewards, values = _timed(timings, "acvs", self.backend.rollouts, inp, candidates, noises.seed)
                record.update(J=values, rewards=rewards)
            ranked = _timed(
                timings,
                "critic",
                self.critic.scores,
                self.instruction,
                inp.state,
                inp.context_latents,
                candidates,
                futures,
            )
            pick = int(np.argmax(ranked))
            chosen, branch = candidates[pick], "critic"
            record.update(critic_scores=ranked, critic_best=pick)
        if self.critic is None and self.has_acvs and gate is not None and gate < float(self.ttc.gamma):
            assert isinstance(self.backend, JaxBackend)
            futures, rewards, values = _timed(timings, "acvs", self.backend.rollouts, inp, candidates, noises.seed)
            j = int(np.argmax(values))
            if self.ttc.rectify == "select":  # execute the candidate ACVS values most
                chosen, branch = candidates[j], "acvs-select"
            else:
                chosen = _timed(timings, "lar", self.backend.rectify, inp, futures[j], noises.seed + 1)
                branch = "lar"
            record.update(J=values, rewards=rewards, chosen_rollout=j)
        t_out = time.perf_counter()
        unified, actions = self._to_robot(chosen)
        _, candidate_actions = self._to_robot(candidates)
        if branch == "lar":
            record["lar_actions"] = actions
        timings["output"] = time.perf_counter() - t_out
        timings["total"] = time.perf_counter() - t0
        current = idx[-1]
        chunk_start = 4 * current / self.video_fps
        record.update(
            branch=branch,
            scores=scores,
            best=best,
            gate_value=gate,
            gamma=float(self.ttc.gamma),
            candidates=candidates,
            candidate_actions=candidate_actions,
            unified_actions=unified,
            timings=timings,
            backend=self.backend.name,
            episode=self.episode,
            decision=self.decision,
            latent=current,
            context_latents=idx,
            episode_start_padding=current < self.n_keep - 1,  # the first latent repeated (streaming.context_indices)
            chunk_start_s=chunk_start,
            lag_s=float(obs.timestamp) - chunk_start,
            control_hz=self.control_hz,
            held_frames=self.clock.held,
            action_kind=self.robot.action_kind,
            text_source=self._text_source,
            guidance=guidance_lib.describe(self.ttc.guidance),
        )
        self.decision += 1
        return ActionChunk(actions=actions, record=record)

    # ------------------------------------------------------------------ γ

    def calibrate_gamma(
        self, shard_dirs: Sequence[str], *, quantile: float = 0.5, num_windows: int = 32, seed: int = 0
    ) -> tuple[float, np.ndarray]:
        """γ from held-out windows (paper §6.2, docs/inference.md "Calibrating γ"): for up to
        `num_windows` action-supervised windows of this embodiment in `shard_dirs` (read by
        the training loader with the checkpoint's statistics, views and geometry, the context
        extended to the policy's n latents), run this policy's proposal + RCS stage with
        NumPy noise seeded by (seed, window) and take the gate value (`ttc.gate_value` of
        TTCConfig.gate: the best S_RCS, or its margin over the others); γ = its `quantile`
        (`ttc.calibrate_gamma`). Sets `self.ttc.gamma` and `self.gamma_calibration` (how: the
        shard sets, quantile, windows, seed and the gate values' range); returns (γ, the gate
        values). Held-out windows are expert states; closed-loop states are the policy's own,
        so a γ for closed loop is better set from closed-loop decisions (docs/inference.md,
        "The gate")."""
        with heldout_loader_config(self.spec, shard_dirs, memory_frames=self.n_keep - 1) as cfg:
            samples = Loader(cfg, process_index=0, process_count=1).samples()
            best, emb_id = [], EMBODIMENT_ID[self.embodiment]
            action_mask = np.broadcast_to(self.robot.mask, (self.action_horizon, self.action_dim)).astype(np.float32)
            for i in range(len(samples)):
                if len(best) >= num_windows:
                    break
                s = samples[i]
                if (
                    s is None
                    or int(s["embodiment"]) != emb_id
                    or not SOURCE_RULES[SOURCES[int(s["source"])]].action_target
                ):
                    continue
                inp = window_context(s, self.n_keep, action_mask)
                candidates, scores = self._propose_and_score_always(inp, self.noises((seed, i)))
                best.append(ttc_lib.gate_value(scores, self.ttc.gate, candidates, action_mask))
        if not best:
            raise PolicyError(f"{list(shard_dirs)}: no action-supervised window of {self.embodiment} to calibrate on")
        gamma = ttc_lib.calibrate_gamma(np.array(best), quantile)
        self.ttc = dataclasses.replace(self.ttc, gamma=gamma)
        self.gamma_calibration = {
            "gamma": gamma,
            "method": f"quantile of the gate value ({self.ttc.gate}) of held-out windows (VAMPolicy.calibrate_gamma)",
            "quantile": float(quantile),
            "shard_dirs": [str(d) for d in shard_dirs],
            "windows": len(best),
            "seed": int(seed),
            "gate": self.ttc.gate,
            # the gate values' range (named for the default gate, the best S_RCS)
            "best_rcs": {"min": float(np.min(best)), "median": float(np.median(best)), "max": float(np.max(best))},
        }
        return gamma, np.array(best)

    def _propose_and_score_always(self, inp: Context, noises: Noises):
        candidates, cache = self.backend.propose(inp, noises.action, noises.future)
        return candidates, self._score(cache, inp, candidates, noises)


def _shard_dirs(run: str | Path) -> list[str]:
    _, config, _ = read_checkpoint_items(run)
    return list(config["data"]["shard_dirs"])


def _check_same_data(spec: PolicySpec, config: dict, stats: dict, where: str) -> None:
    """ACVS must see the context VAM sees: same views, latents, text length and statistics."""
    if config.get("data_source") != "loader":
        return  # trained on synthetic batches: nothing recorded to compare
    data = config["data"]
    views = tuple(data.get("views") or ())
    if views and views != spec.views:
        raise SpecError(f"{where}: ACVS trained on views {list(views)}, VAM on {list(spec.views)}")
    if data.get("text_len") != spec.text_len:
        raise SpecError(f"{where}: ACVS text_len {data.get('text_len')} != VAM's {spec.text_len}")
    table = (stats.get("stats") or {}).get("embodiments")
    if table is not None and table != spec.stats["embodiments"]:
        raise SpecError(f"{where}: ACVS was trained with other normalisation statistics than VAM")


def _text_source(spec: PolicySpec, *, sets: Sequence[ShardSet] = (), cached: dict | None = None):
    """instruction -> (embedding [L, D] at true length, where it came from): the embedding the
    shards (or the export) hold for that instruction, else the build record's text encoder."""
    cached = dict(cached or {})
    holder: dict[str, Any] = {}

    def lookup(instruction: str) -> tuple[np.ndarray, str]:
        tid = spec.texts.get(instruction)
        if tid is not None and tid in cached:
            return cached[tid], "export"
        if tid is not None:
            for s in sets:
                if tid in s.texts:
                    return s.text_embedding(tid), "shards"
        if "encoder" not in holder:
            try:
                holder["encoder"] = make_text_encoder(spec.text_encoder)
            except (ValueError, OSError, ImportError) as e:
                raise PolicyError(
                    f"instruction {instruction!r} has no cached embedding and the text encoder "
                    f"{spec.text_encoder!r} of the build record cannot be built here ({e}); pass text_encoder="
                ) from e
        emb = np.asarray(holder["encoder"].encode([instruction])[0], np.float32)
        if emb.ndim != 2 or emb.shape[1] != spec.text_dim:
            raise PolicyError(
                f"text encoder {spec.text_encoder!r} gives {emb.shape}, the model needs [L, {spec.text_dim}]"
            )
        return emb, f"encoder {spec.text_encoder}"

    return lookup
