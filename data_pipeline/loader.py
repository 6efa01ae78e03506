"""The grain loader: windows cut at load time from episode shards, mixed across sources,
with the per-sample supervision masks of docs/data.md ("Supervision masks per source"; fields:
tau0_jax.base.fields).

Pipeline (every stage a grain `MapDataset`, so any position can be computed directly and
the iterator state is a position, not a buffer):

    per source s with weight w_s > 0:
        WindowIndex(s)            every valid window (episode, current latent) of s's
                                  episodes; windows never cross an episode (WindowGeometry)
        .shuffle(seed_s)          seed_s derived from (seed, source id)
        .repeat(num_epochs)       re-seeded per epoch: every epoch of s is a new permutation
    MapDataset.mix(sources, w)    deterministic weighted interleave (grain's mix): every
                                  block of positions holds each source in proportion w_s
    [process_index::process_count]
    .map(WindowDecoder)           read latents/actions/state/rewards/text, normalise, masks
    .map_with_index(_SampleId)    sample_id = (global batch, position in it)
    .batch(global_batch_size / process_count, drop_remainder=True)      fixed shapes
    .to_iter_dataset(threads).mp_prefetch(num_workers)                  worker processes
    LoaderIterator                per-source counters, bad-record counts, checkpoint state

Multi-host: process p of n takes mixture positions p, p+n, p+2n, ...; its local batch b
holds positions (b*B_local + i)*n + p, so the n local batches of step b together are
exactly the global batch b a single process with batch B_global would draw. Every sample
carries `sample_id` = (b, i*n + p), its position in that global batch (fields.py), which
keys its training noise, so the n-process run computes what the 1-process run does.

Workers: with `num_workers > 0` the batches are decoded in grain mp_prefetch worker
processes, each of which exits within a second of its parent's death
(`data_pipeline.processes.exit_with_parent`), so a killed training process leaves no
orphaned workers.

Resume: `LoaderIterator.get_state()` is a small JSON dict (grain's position plus the
counters); save it with orbax through grain's checkpoint handler (`save_args` /
`restore_args` below). A resumed run with the same config, process count and worker count
sees exactly the samples the uninterrupted run would have.

Changing the weights on resume is allowed: the run continues at the same global position
of the *new* mixture, so the proportions follow the new weights from the first resumed
batch; each source picks up at the position it would have reached had the new weights
been in force from the start (≈ position × new share), i.e. a source whose share grew
skips ahead in its shuffled stream and one whose share shrank revisits windows. Nothing
is lost or duplicated beyond that and it stays deterministic; the change is logged.

Bad records (undecodable, wrong shape, non-finite, clocks inconsistent with the geometry)
raise `BadRecordError` naming the shard file, record numbers and episode. With
`on_bad_record="skip"` the sample is replaced, deterministically, by the same window
position in the next episode of that source, the skip is logged with the same message,
and counted (`LoaderIterator.bad_records_skipped`, per batch in the `_skipped` field that
the iterator strips).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import grain
import jax
import numpy as np
from absl import flags

from data_pipeline import labels
from data_pipeline.processes import exit_with_parent
from data_pipeline.shards import EpisodeRef, ShardSet
from tau0_jax.base import fields
from tau0_jax.base.canvas import assemble_canvas, norm_table, normalize, pad_text
from tau0_jax.base.fields import SOURCE_ID, SOURCES
from tau0_jax.base.masks import SOURCE_RULES, supervision_masks, zero_unmasked
from tau0_jax.base.schema import (
    ACTION_DIM,
    EMBODIMENT_ID,
    SLOT_OFFSET,
    SLOTS,
    STATE_DIM,
    VIEW_NAMES,
    SchemaError,
    embodiment_table,
)
from tau0_jax.configs import ConfigError, LoaderConfig

__all__ = [
    "ITERATOR_ITEM",
    "BadRecordError",
    "Loader",
    "LoaderConfig",
    "LoaderIterator",
    "WindowDecoder",
    "WindowIndex",
    "device_slots",
    "exit_with_parent",
    "restore_args",
    "save_args",
]

log = logging.getLogger(__name__)

# What reading a broken record raises (ShardError/SchemaError are RuntimeError/ValueError);
# programming errors (TypeError, AttributeError, ...) are not data errors and propagate.
_DATA_ERRORS = (RuntimeError, ValueError, KeyError, IndexError, OSError, EOFError)

ITERATOR_ITEM = "loader"  # the item name of the iterator state in an orbax CheckpointManager


class BadRecordError(RuntimeError):
    """A record the loader cannot turn into a sample; the message names shard and record."""


def device_slots(kinds: Sequence[str] = ("ee_pos", "ee_quat", "gripper")) -> np.ndarray:
    """[37] bool: the unified-vector dims of every `<side>_<kind>` slot (UMI: EE pose + gripper)."""
    m = np.zeros(ACTION_DIM, bool)
    for name, width in SLOTS:
        if any(name.endswith("_" + k) for k in kinds):
            m[SLOT_OFFSET[name] : SLOT_OFFSET[name] + width] = True
    return m


# ----------------------------------------------------------------------------------------
# The index of valid windows of one source
# ----------------------------------------------------------------------------------------


class WindowIndex(Sequence):
    """All valid windows of one source as a random-access sequence of window refs.

    Element i is `(source_id, set_id, episode, current)`: episode `episode` of shard set
    `set_id` and the window whose current latent is `current`. Memory is O(episodes):
    windows are located by a binary search over the cumulative window counts.
    """

    def __init__(self, source: str, episodes: Sequence[tuple[int, int, int]], memory_frames: int):
        # episodes: (set_id, episode index in the set, number of windows > 0); the w-th
        # window of an episode has current latent memory_frames + w (WindowGeometry)
        self.source_id = SOURCE_ID[source]
        self.memory_frames = memory_frames
        self.set_id = np.array([e[0] for e in episodes], np.int64)
        self.episode = np.array([e[1] for e in episodes], np.int64)
        counts = np.array([e[2] for e in episodes], np.int64)
        self.first_window = np.concatenate([[0], np.cumsum(counts)])

    def __len__(self) -> int:
        return int(self.first_window[-1])

    def __getitem__(self, i):
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(f"window {i} outside [0, {len(self)})")
        e = int(np.searchsorted(self.first_window, i, side="right")) - 1
        return (
            self.source_id,
            int(self.set_id[e]),
            int(self.episode[e]),
            self.memory_frames + i - int(self.first_window[e]),
        )

    def next_episode_window(self, ref: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
        """The same window offset in the source's next episode (clipped): the skip fallback."""
        _, set_id, episode, current = ref
        e = int(np.flatnonzero((self.set_id == set_id) & (self.episode == episode))[0])
        nxt = (e + 1) % len(self.episode)
        count = int(self.first_window[nxt + 1] - self.first_window[nxt])
        offset = min(current - self.memory_frames, count - 1)
        return self[int(self.first_window[nxt]) + offset]


# ----------------------------------------------------------------------------------------
# One window -> one sample
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Layout:
    """Shapes shared by every sample (fixed across the run)."""

    views: tuple[str, ...]  # canvas slots, in canvas order
    latent_shape: tuple[int, int, int]  # (h, w, z) per view
    text_dim: int
    slots: dict[str, str] = dataclasses.field(default_factory=dict)  # shard view -> slot (identity if absent)
    described: str = ""  # each shard set's views -> slots, for error messages

    def slot(self, view: str) -> str:
        return self.slots.get(view, view)


def view_slot_map(cfg: LoaderConfig) -> dict[str, str]:
    """LoaderConfig.view_slots ("VIEW=SLOT", ...) as {view: slot}; ConfigError naming a bad entry."""
    out: dict[str, str] = {}
    for entry in cfg.view_slots:
        view, sep, slot = (x.strip() for x in entry.partition("="))
        if not sep or view not in VIEW_NAMES or slot not in VIEW_NAMES:
            raise ConfigError(
                f"LoaderConfig.view_slots entry {entry!r} is not VIEW=SLOT with both in {list(VIEW_NAMES)}"
            )
        if view in out:
            raise ConfigError(f"LoaderConfig.view_slots maps {view!r} twice ({cfg.view_slots})")
        out[view] = slot
    return out


class WindowDecoder:
    """Picklable map: window ref -> sample dict of fields.py (one sample, no batch dim).

    Shard sets are opened lazily in whichever process runs it (mp_prefetch workers)."""

    def __init__(self, cfg: LoaderConfig, layout: _Layout, norm: dict, indexes: dict[int, WindowIndex]):
        self.cfg = cfg
        self.layout = layout
        self.norm = norm  # embodiment -> {"action"|"state": (shift, scale)}
        self.indexes = indexes  # source id -> WindowIndex (for the skip fallback)
        self.umi_slots = device_slots()
        self._sets: list[ShardSet] | None = None
        self._texts: dict[tuple[int, str], np.ndarray] = {}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_sets"], state["_texts"] = None, {}
        return state

    def _set(self, set_id: int) -> ShardSet:
        if self._sets is None:
            self._sets = [ShardSet.open(d) for d in self.cfg.shard_dirs]
        return self._sets[set_id]

    def __call__(self, ref) -> dict[str, np.ndarray]:
        skipped = 0
        while True:
            try:
                sample = self.decode(ref)
                sample["_skipped"] = np.array(skipped, np.int32)
                return sample
            except BadRecordError as e:
                if self.cfg.on_bad_record == "raise" or skipped >= self.cfg.max_skips_per_sample:
                    raise
                log.warning("skipping bad record: %s", e)
                skipped += 1
                ref = self.indexes[ref[0]].next_episode_window(ref)

    def _where(self, set_id: int, ep: EpisodeRef, lat: slice) -> str:
        recs = [r for r, a, b in ep.records if r == ep.records[0][0] or (a < lat.stop and b > lat.start)]
        return (
            f"{Path(self.cfg.shard_dirs[set_id]) / ep.shard} records {recs} "
            f"(episode {ep.episode_id}, latents [{lat.start}, {lat.stop}))"
        )

    def decode(self, ref) -> dict[str, np.ndarray]:
        source_id, set_id, episode, current = (int(x) for x in ref)
        source = SOURCES[source_id]
        ss = self._set(set_id)
        ep_ref = ss.episodes[episode]
        lat = self.cfg.geometry.latent_slice(current)
        where = self._where(set_id, ep_ref, lat)
        try:
            ep = ss.read_episode(ep_ref, latent_range=(lat.start, lat.stop))
            sample = self._assemble(source, ep, current, set_id, where)
        except BadRecordError:
            raise
        except _DATA_ERRORS as e:  # a read/decode/shape failure is a bad record: name it
            raise BadRecordError(f"{where}: {type(e).__name__}: {e}") from e
        sample["window"] = np.array([source_id, set_id, episode, current], np.int32)
        return sample

    def _assemble(self, source: str, ep, current: int, set_id: int, where: str) -> dict:
        """ep holds the window's latents only (read with latent_range = the window)."""
        g, lay, cfg = self.cfg.geometry, self.layout, self.cfg
        steps = g.step_slice(current)
        rule = SOURCE_RULES[source]
        T, (h, w, z), V = g.num_frames, lay.latent_shape, len(lay.views)

        # canvas [T, h, V*w, z]; views concatenated along W, missing views zeros (tau0_jax.base.canvas)
        try:
            by_slot = {lay.slot(v): x for v, x in ep.latents.items()}  # e.g. an ego clip in the head slot
            canvas, present = assemble_canvas(by_slot, lay.views, (T, h, w, z))
        except ValueError as e:
            raise BadRecordError(f"{where}: {e}") from e

        uses_clock = rule.action_input or rule.state or rule.reward
        H_a = g.action_horizon
        actions = np.zeros((H_a, ACTION_DIM), np.float32)
        action_obs = np.zeros((H_a, ACTION_DIM), bool)
        state = np.zeros(STATE_DIM, np.float32)
        state_obs = np.zeros(STATE_DIM, bool)
        rewards = np.zeros(H_a, np.float32)
        reward_obs = np.zeros(H_a, bool)
        if uses_clock:
            if ep.actions.shape[1:] != (ACTION_DIM,) or ep.state.shape[1:] != (STATE_DIM,):
                raise BadRecordError(
                    f"{where}: actions {ep.actions.shape} / state {ep.state.shape} are not [T, {ACTION_DIM}]"
                )
            if steps.stop > ep.num_steps:
                raise BadRecordError(
                    f"{where}: action chunk steps [{steps.start}, {steps.stop}) "
                    f"beyond the episode's {ep.num_steps} steps"
                )
            if int(ep.latent_step[current]) != steps.start:
                raise BadRecordError(
                    f"{where}: latent_step of current latent {current} is "
                    f"{int(ep.latent_step[current])}, the geometry says {steps.start}"
                )
            shift, scale = self._norm(ep.embodiment, "action", where)
            actions = normalize(ep.actions[steps], shift, scale)
            action_obs = ep.action_mask[steps] > 0
            shift, scale = self._norm(ep.embodiment, "state", where)
            state = normalize(ep.state[steps.start], shift, scale)
            state_obs = ep.state_mask[steps.start] > 0
            if rule.reward:  # labels at load time, from the stored segments (cfg.rewards: the label shape)
                try:
                    all_rewards, all_mask = labels.labels_for(
                        ep,
                        discount_per_second=cfg.rewards.discount_per_second,
                        failure_value=cfg.rewards.failure_value,
                        baseline=cfg.rewards.baseline,
                    )
                except (ValueError, SchemaError) as e:
                    raise BadRecordError(f"{where}: reward labels: {e}") from e
                rewards, reward_obs = all_rewards[steps], all_mask[steps] > 0
            for name, x, m in (
                ("actions", actions, action_obs),
                ("state", state, state_obs),
                ("rewards", rewards, reward_obs),
            ):
                if not np.isfinite(x[m]).all():
                    raise BadRecordError(f"{where}: observed {name} are not finite")

        text, text_mask = self._text(set_id, ep.text_id)
        masks = supervision_masks(
            source,
            n_context=g.n_context,
            num_frames=T,
            view_present=present,
            state_present=state_obs,
            action_observed=action_obs,
            reward_labelled=reward_obs,
            umi_action_slots=self.umi_slots,
            umi_state_slots=self.umi_slots,
            umi_action_weight=cfg.umi_action_weight,
        )
        sample = {
            "latents": canvas,
            "text": text,
            "text_mask": text_mask,
            "state": state,
            "actions": actions,
            "rewards": rewards,
            **masks,
            "source": np.int32(SOURCE_ID[source]),
            "embodiment": np.int32(EMBODIMENT_ID[ep.embodiment]),
        }
        return zero_unmasked(sample, views=V)

    def _norm(self, embodiment: str, kind: str, where: str) -> tuple[np.ndarray, np.ndarray]:
        if embodiment not in self.norm:
            raise BadRecordError(f"{where}: no normalisation statistics for embodiment {embodiment!r}")
        return self.norm[embodiment][kind]

    def _text(self, set_id: int, text_id: str) -> tuple[np.ndarray, np.ndarray]:
        L, D = self.cfg.text_len, self.layout.text_dim
        if not text_id:
            return pad_text(None, L, D)
        key = (set_id, text_id)
        emb = self._texts.get(key)
        if emb is None:
            emb = self._set(set_id).text_embedding(text_id)
            if emb.ndim != 2 or emb.shape[1] != D:
                raise BadRecordError(
                    f"text {text_id!r} of {self.cfg.shard_dirs[set_id]}: embedding shape {emb.shape}, expected [L, {D}]"
                )
            if len(self._texts) > 4096:  # bounded per-process cache of distinct instructions
                self._texts.clear()
            self._texts[key] = emb
        return pad_text(emb, L, D)  # tau0_jax.base.canvas, shared with the policy


# ----------------------------------------------------------------------------------------
# The pipeline
# ----------------------------------------------------------------------------------------


def _absl_flags_parsed() -> None:
    """grain's mp_prefetch reads absl flags (with defaults) when JAX's profiler is loaded;
    outside an absl app they are unparsed, so mark them parsed (their defaults) once."""
    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()


class _SampleId:
    """Picklable `map_with_index`: element k of process p's stream (of n) is mixture position
    m = k·n + p, i.e. position i·n + p of global batch b, where (b, i) = divmod(k, B_local)."""

    def __init__(self, process_index: int, process_count: int, local_batch_size: int):
        self.p, self.n, self.local = process_index, process_count, local_batch_size

    def __call__(self, k: int, sample: dict) -> dict:
        b, i = divmod(int(k), self.local)
        sample["sample_id"] = fields.sample_ids(b, [i * self.n + self.p])[0]
        return sample


def _stream_seed(seed: int, source_id: int) -> int:
    return int(np.random.SeedSequence([seed, source_id]).generate_state(1)[0])


class Loader:
    """Builds the grain pipeline of the module docstring for one process.

    Construction reads only the shard sets' index.json / stats.json (no records)."""

    def __init__(self, cfg: LoaderConfig, *, process_index: int | None = None, process_count: int | None = None):
        """process_index / process_count default to JAX's (jax.process_index(), ...)."""
        if process_index is None or process_count is None:
            process_index, process_count = jax.process_index(), jax.process_count()
        if not cfg.shard_dirs:
            raise ConfigError("LoaderConfig.shard_dirs is empty")
        if not 0 <= process_index < process_count:
            raise ConfigError(f"process_index {process_index} outside [0, {process_count})")
        if cfg.global_batch_size % process_count:
            raise ConfigError(
                f"LoaderConfig.global_batch_size={cfg.global_batch_size} is not divisible "
                f"by the process count {process_count}"
            )
        if cfg.weights and len(cfg.weights) != len(SOURCES):
            raise ConfigError(
                f"LoaderConfig.weights needs {len(SOURCES)} values in the order {SOURCES}, got {cfg.weights}"
            )
        if any(wt < 0 for wt in cfg.weights):
            raise ConfigError(f"LoaderConfig.weights must be >= 0, got {cfg.weights}")
        self.cfg = cfg
        self.process_index, self.process_count = process_index, process_count
        self.local_batch_size = cfg.global_batch_size // process_count
        sets = [ShardSet.open(d) for d in cfg.shard_dirs]  # registers their declared embodiments
        self.embodiments = embodiment_table(ref.embodiment for s in sets for ref in s.episodes)
        self.layout = self._layout(sets)
        self.stats = self._stats(sets)
        self.indexes, self.hours = self._index(sets)
        self.weights = self._weights()
        self._decoder = WindowDecoder(cfg, self.layout, self._norm_table(), self.indexes)
        for s in sets:
            s.close()

    # -- construction ----------------------------------------------------------------------

    def _layout(self, sets: list[ShardSet]) -> _Layout:
        cfg = self.cfg
        shapes = {tuple(s.latent_shape) for s in sets if s.latent_shape}
        if len(shapes) != 1:
            raise ConfigError(f"shard sets {cfg.shard_dirs} must share one latent shape, got {sorted(shapes)}")
        slots = view_slot_map(cfg)
        slot = lambda v: slots.get(v, v)
        union = {slot(v) for s in sets for v in s.views}
        views = cfg.views or tuple(v for v in VIEW_NAMES if v in union)
        unknown = [v for v in views if v not in VIEW_NAMES]
        if unknown:
            raise ConfigError(f"LoaderConfig.views: unknown views {unknown}; known: {VIEW_NAMES}")
        described = "; ".join(
            f"{s.directory}: {', '.join(f'{v}->{slot(v)}' if slot(v) != v else v for v in s.views)}" for s in sets
        )
        dropped = sorted(union - set(views), key=VIEW_NAMES.index)
        if dropped:
            raise ConfigError(
                f"LoaderConfig.views {list(views)} leaves out canvas slot(s) {dropped} that the shard sets fill "
                f"(their views -> slots: {described}); add them to LoaderConfig.views or map them with "
                f"LoaderConfig.view_slots"
            )
        empty = [v for v in views if v not in union]
        if empty:
            log.warning(
                "loader: LoaderConfig.views %s include %s, which no shard set fills (%s): those canvas "
                "columns are zeros with view_mask 0",
                list(views),
                empty,
                described,
            )
        for s in sets:  # two cameras of one episode must not land in one slot
            for ref in s.episodes:
                taken = [slot(v) for v in ref.views]
                if len(set(taken)) < len(taken):
                    raise ConfigError(
                        f"{s.directory}: episode {ref.episode_id} has views {list(ref.views)}, which "
                        f"LoaderConfig.view_slots {list(cfg.view_slots)} puts into one canvas slot"
                    )
        dims = {int(t["dim"]) for s in sets for t in s.texts.values()}
        if len(dims) > 1:
            raise ConfigError(f"shard sets {cfg.shard_dirs} mix text embedding dims {sorted(dims)}")
        h, w, z = shapes.pop()
        return _Layout(
            views=tuple(views),
            latent_shape=(h, w, z),
            text_dim=dims.pop() if dims else 0,
            slots=slots,
            described=described,
        )

    def describe_views(self) -> str:
        """Each shard set's views and the canvas slots they fill (for error messages)."""
        return self.layout.described

    def _stats(self, sets: list[ShardSet]) -> dict:
        """One stats.json-format table for every set: `stats_path`, or the sets' own, which
        must agree on every embodiment they share (one normalisation per embodiment, the one
        stored with the checkpoint and used to de-normalise actions at deployment)."""
        if self.cfg.stats_path:
            return json.loads(Path(self.cfg.stats_path).read_text())
        tables = [s.stats for s in sets if s.stats is not None]
        if len(tables) < len(sets):
            missing = [str(s.directory) for s in sets if s.stats is None]
            raise ConfigError(f"shard sets without stats.json: {missing} (run finalize, or set stats_path)")
        merged: dict[str, dict] = {}
        for stats in tables:
            for emb, table in stats["embodiments"].items():
                if emb in merged and merged[emb] != table:
                    raise ConfigError(
                        f"shard sets {self.cfg.shard_dirs} have different statistics for "
                        f"embodiment {emb!r}; set LoaderConfig.stats_path to one table"
                    )
                merged[emb] = table
        return {**tables[0], "embodiments": merged}

    def _norm_table(self) -> dict:
        """embodiment -> "action"|"state" -> (shift, scale); x_normalised = (x - shift) / scale."""
        return norm_table(self.stats, self.cfg.normalization)  # tau0_jax.base.canvas, shared with the policy

    def _index(self, sets: list[ShardSet]) -> tuple[dict[int, WindowIndex], dict[str, float]]:
        g = self.cfg.geometry
        per_source: dict[str, list[tuple[int, int, int]]] = {s: [] for s in SOURCES}
        hours = dict.fromkeys(SOURCES, 0.0)
        for set_id, ss in enumerate(sets):
            for e, ep in enumerate(ss.episodes):
                if ep.source not in per_source:
                    raise ConfigError(f"{ss.directory}: episode {ep.episode_id} has unknown source {ep.source!r}")
                rule = SOURCE_RULES[ep.source]
                uses_clock = rule.action_input or rule.state or rule.reward
                if uses_clock:
                    ratio = ep.control_hz / ep.video_fps
                    if abs(ratio - g.control_steps_per_frame) > 1e-6:
                        raise ConfigError(
                            f"{ss.directory / ep.shard}: episode {ep.episode_id} has control_hz/video_fps = "
                            f"{ep.control_hz}/{ep.video_fps} = {ratio:g} but the geometry's "
                            f"control_steps_per_frame is {g.control_steps_per_frame:g}"
                        )
                n = g.num_windows(ep.num_latents, ep.num_steps if uses_clock else None)
                hours[ep.source] += ep.duration_s / 3600.0
                if n > 0:
                    per_source[ep.source].append((set_id, e, n))
        indexes = {}
        for source, eps in per_source.items():
            if eps:
                indexes[SOURCE_ID[source]] = WindowIndex(source, eps, g.memory_frames)
        if not indexes:
            raise ConfigError(
                f"no episode in {self.cfg.shard_dirs} is long enough for a window of {g.num_frames} latents"
            )
        return indexes, hours

    def _weights(self) -> dict[int, float]:
        """Source id -> mixture weight, over the sources that take part."""
        if not self.cfg.weights:
            w = {sid: self.hours[SOURCES[sid]] for sid in self.indexes}
            if not any(v > 0 for v in w.values()):
                w = dict.fromkeys(self.indexes, 1.0)
            return {sid: v for sid, v in w.items() if v > 0}
        out = {}
        for sid, wt in enumerate(self.cfg.weights):
            if wt == 0:
                continue
            if sid not in self.indexes:
                raise ConfigError(
                    f"LoaderConfig.weights gives source {SOURCES[sid]!r} weight {wt} but "
                    f"{self.cfg.shard_dirs} have no window of it"
                )
            out[sid] = float(wt)
        if not out:
            raise ConfigError(f"LoaderConfig.weights {self.cfg.weights} select no source")
        return out

    # -- datasets --------------------------------------------------------------------------

    @property
    def num_windows(self) -> dict[str, int]:
        return {SOURCES[sid]: len(idx) for sid, idx in self.indexes.items()}

    def window_refs(self) -> grain.MapDataset:
        """This process's stream of window refs (source, set, episode, current): no decoding."""
        streams, weights = [], []
        for sid, wt in sorted(self.weights.items()):
            ds = grain.MapDataset.source(self.indexes[sid]).shuffle(seed=_stream_seed(self.cfg.seed, sid))
            streams.append(ds.repeat(self.cfg.num_epochs))
            weights.append(wt)
        mixed = grain.MapDataset.mix(streams, weights) if len(streams) > 1 else streams[0]
        return mixed[self.process_index :: self.process_count]

    def samples(self) -> grain.MapDataset:
        """This process's stream of decoded samples (fields.py, no batch dim), each with its
        `sample_id` (fields.py: the sample's global batch and position in it)."""
        ids = _SampleId(self.process_index, self.process_count, self.local_batch_size)
        return self.window_refs().map(self._decoder).map_with_index(ids)

    def batches(self) -> grain.MapDataset:
        """Fixed-shape local batches of `global_batch_size / process_count` samples."""
        return self.samples().batch(self.local_batch_size, drop_remainder=True)

    def iterator(self) -> LoaderIterator:
        """The training iterator (mp_prefetch workers when num_workers > 0)."""
        cfg = self.cfg
        ds = self.batches().to_iter_dataset(
            grain.ReadOptions(num_threads=max(cfg.read_threads, 1), prefetch_buffer_size=max(cfg.read_threads, 1))
        )
        if cfg.num_workers > 0:
            _absl_flags_parsed()
            ds = ds.mp_prefetch(
                grain.MultiprocessingOptions(
                    num_workers=cfg.num_workers, per_worker_buffer_size=cfg.worker_buffer_size
                ),
                worker_init_fn=exit_with_parent,
            )
        return LoaderIterator(iter(ds), self.weights)

    def batch_shapes(self) -> dict[str, tuple[int, ...]]:
        """fields.batch_shapes of this process's batches."""
        g, (h, w, z) = self.cfg.geometry, self.layout.latent_shape
        return fields.batch_shapes(
            batch=self.local_batch_size,
            frames=g.num_frames,
            height=h,
            width=w,
            views=len(self.layout.views),
            channels=z,
            text_len=self.cfg.text_len,
            text_dim=self.layout.text_dim,
            state_dim=STATE_DIM,
            action_horizon=g.action_horizon,
            action_dim=ACTION_DIM,
        )


# ----------------------------------------------------------------------------------------
# The iterator: counters + checkpointable state
# ----------------------------------------------------------------------------------------


class LoaderIterator(grain.DatasetIterator):
    """Batches of the loader with per-source sample counters; a grain `DatasetIterator`, so
    grain's orbax checkpoint handler saves and restores it (`save_args` / `restore_args`).

    Counters are this process's: sum them over processes for global numbers."""

    def __init__(self, inner: grain.DatasetIterator, weights: dict[int, float]):
        super().__init__([inner])
        self._inner = inner
        self.weights = {SOURCES[sid]: wt for sid, wt in sorted(weights.items())}
        self.source_counts = dict.fromkeys(SOURCES, 0)
        self.bad_records_skipped = 0
        self.batches = 0

    def __next__(self) -> dict[str, np.ndarray]:
        batch = next(self._inner)
        self.bad_records_skipped += int(np.sum(batch.pop("_skipped")))
        ids, counts = np.unique(batch["source"], return_counts=True)
        for sid, n in zip(ids.tolist(), counts.tolist(), strict=True):
            self.source_counts[SOURCES[sid]] += n
        self.batches += 1
        return batch

    def metrics(self) -> dict[str, int]:
        """Counters for the training log: samples per source, skipped bad records, batches."""
        out = {f"loader/samples/{k}": v for k, v in self.source_counts.items()}
        out["loader/bad_records_skipped"] = self.bad_records_skipped
        out["loader/batches"] = self.batches
        return out

    def get_state(self) -> dict[str, Any]:
        return {
            "pipeline": self._inner.get_state(),
            "source_counts": dict(self.source_counts),
            "bad_records_skipped": self.bad_records_skipped,
            "batches": self.batches,
            "weights": dict(self.weights),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        if state.get("weights") != self.weights:
            log.warning(
                "loader mixture weights changed on resume: %s -> %s; continuing at batch %d of the "
                "new mixture (see data_pipeline.loader docstring)",
                state.get("weights"),
                self.weights,
                state.get("batches", 0),
            )
        self._inner.set_state(state["pipeline"])
        self.source_counts = {name: int(state["source_counts"].get(name, 0)) for name in SOURCES}
        self.bad_records_skipped = int(state["bad_records_skipped"])
        self.batches = int(state["batches"])

    def __str__(self) -> str:
        return f"LoaderIterator(weights={self.weights})"


def save_args(iterator: LoaderIterator):
    """Orbax save args for the iterator (grain's handler): `manager.save(step,
    args=ocp.args.Composite(**{ITERATOR_ITEM: save_args(it), ...}))`."""
    return grain.checkpoint.CheckpointSave(iterator)


def restore_args(iterator: LoaderIterator):
    """Orbax restore args: restores the state into `iterator` (built from the same config)."""
    return grain.checkpoint.CheckpointRestore(iterator)
