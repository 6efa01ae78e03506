"""The corpus jobs behind `python -m data_pipeline`: ingest, build, finalize, inspect.

Slicing: `num_shards=N, shard_index=i` makes job i take files[i::N] of the sorted input list,
so N machines (array jobs, or the hosts of a JAX multi-host job) process disjoint slices and
their outputs merge (ingest: one episodes directory; build: manifests -> index.json).

Resuming: ingest writes a done-record per input file (`_done/<hash of its path>.json`: its
episodes, or the skip reason, and the input's identity) after the episodes; build writes each
shard's manifest after the shard. A rerun skips an input whose record holds the same
identity (path, size and modification time of the file and of its sidecars, the topic map's
contents, the ingest options) and was not skipped; a skipped input, or one whose identity
changed (a fixed log, a corrected topic map), is ingested again and its old episodes are
replaced. So an interrupted job finishes without redoing work, and a fix is picked up.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import logging
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from data_pipeline import encode, episode_files, ingest, labels, lerobot, shards, stats, text
from data_pipeline.ego import CorruptFileError, IngestError
from data_pipeline.processes import exit_with_parent
from data_pipeline.shards import ShardSet, shard_name
from data_pipeline.topic_maps import TopicMapError, load_topic_map
from tau0_jax.convert import vae as vae_convert

log = logging.getLogger("data_pipeline")


@dataclass
class Summary:
    files_read: int = 0
    files_already_done: int = 0
    files_redone: int = 0  # skipped before, or changed since: ingested again
    episodes_written: int = 0
    files_skipped: list[dict] = field(default_factory=list)  # {"path", "reason", "corrupt": truncated or corrupt}
    notes: list[str] = field(default_factory=list)
    segments_skipped: list[str] = field(default_factory=list)  # invalid label segments, each named
    nonfinite: list[str] = field(default_factory=list)  # episodes with NaN/inf state/action steps, each named
    shards_written: int = 0
    shards_skipped: int = 0

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def text(self) -> str:
        lines = [
            (
                f"files read: {self.files_read} (already done: {self.files_already_done}, "
                f"ingested again after a skip or a change: {self.files_redone})"
            ),
            f"episodes written: {self.episodes_written}",
        ]
        if self.shards_written or self.shards_skipped:
            lines.append(f"shards written: {self.shards_written}, finished shards skipped: {self.shards_skipped}")
        corrupt = sum(bool(s.get("corrupt")) for s in self.files_skipped)
        lines.append(
            f"files skipped: {len(self.files_skipped)}" + (f" (truncated or corrupt: {corrupt})" if corrupt else "")
        )
        lines += [f"  {s['path']}: {s['reason']}" for s in self.files_skipped]
        lines.append(f"label segments skipped: {len(self.segments_skipped)}")
        lines += [f"  {s}" for s in self.segments_skipped]
        lines.append(f"episodes with non-finite state/action steps: {len(self.nonfinite)}")
        lines += [f"  {s}" for s in self.nonfinite]
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def _slice(items: list, num_shards: int, shard_index: int) -> list:
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise ValueError(f"--shard-index {shard_index} must be in [0, --num-shards={num_shards})")
    return items[shard_index::num_shards]


def _progress(iterable, total: int, desc: str, enabled: bool, unit: str = "file"):
    if not enabled:
        return iterable
    return tqdm(iterable, total=total, desc=desc, unit=unit)


# ----------------------------------------------------------------------------------------
# ingest
# ----------------------------------------------------------------------------------------


def find_inputs(inputs: list[str | Path]) -> list[Path]:
    """Every .mcap / .mp4 under the given files or directories, and one input per episode of
    every LeRobot dataset among or under them (`<root>/#episode-000012`, data_pipeline.lerobot;
    the dataset's own MP4s are its cameras, never ego clips), sorted. A Hub id (`lerobot/pusht`)
    is refused naming the download step."""
    out = set()
    for x in inputs:
        p = Path(x)
        if p.is_dir():
            roots = lerobot.find_datasets(p)
            for root in roots:
                out.update(lerobot.episode_inputs(root))
            out.update(
                q
                for q in p.rglob("*")
                if q.suffix in (".mcap", ".mp4") and q.is_file() and not any(q.is_relative_to(r) for r in roots)
            )
        elif p.exists():
            out.add(p)
        elif lerobot.looks_like_hub_id(str(x)):
            raise FileNotFoundError(
                f"input {x} is not a local path; it looks like a Hugging Face Hub dataset id. Ingest reads local "
                f"directories only: download it first (huggingface-cli download --repo-type dataset {x} "
                "--local-dir DIR) and pass DIR"
            )
        else:
            raise FileNotFoundError(f"input {p} does not exist")
    return sorted(out)


def _mapped(path: Path) -> bool:
    """Whether the input is read through a topic map (an MCAP log, a LeRobot episode)."""
    return path.suffix == ".mcap" or lerobot.is_episode_input(path)


def _input_key(path: Path) -> str:
    return hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:10]


def _topic_map_for(path: Path, default: str | None):
    """`topic_map.yaml` next to the log wins over the job's --topic-map."""
    local = path.parent / "topic_map.yaml"
    if local.exists():
        return load_topic_map(local)
    return load_topic_map(default) if default else None


def check_topic_maps(files: list[Path], default: str | None) -> None:
    """Load each topic map the job may use (`default`, the --topic-map, and every
    `topic_map.yaml` beside an MCAP input) once, before any input is read: a bad map is one
    TopicMapError naming the map and the key, not the same skip reason for every log."""
    if default:
        load_topic_map(default)
    for directory in sorted({f.parent for f in files if f.suffix == ".mcap"}):
        if (directory / "topic_map.yaml").exists():
            load_topic_map(directory / "topic_map.yaml")
    for root in sorted({lerobot.dataset_root(f) for f in files if lerobot.is_episode_input(f)}):
        tm = _topic_map_for(root / "#", default)
        if tm is None:
            raise TopicMapError(
                f"{root}: a LeRobot dataset needs a map of its features (--topic-map, or topic_map.yaml in the "
                "dataset root; data_pipeline.lerobot)"
            )
        lerobot.check_map(tm, root)


def input_identity(
    path: Path, topic_map: str | None, video_fps: float, control_hz: float, nonfinite: str = "mask"
) -> str:
    """What an ingest of `path` depends on, hashed: the file's and its sidecars' (`<stem>.*`)
    path, size and modification time, the topic map in force (its contents) and the options."""
    try:
        loaded = _topic_map_for(path, topic_map) if _mapped(path) else None
        tm = repr(loaded) if loaded is not None else None
    except TopicMapError as e:
        loaded, tm = None, f"invalid topic map: {e}"
    if lerobot.is_episode_input(path):
        files = lerobot.episode_files(path, loaded)
    else:
        files = sorted(q for q in path.parent.glob(glob.escape(path.stem) + ".*") if q.is_file())
    parts = [(str(q.resolve()), q.stat().st_size, q.stat().st_mtime_ns) for q in files]
    return hashlib.sha1(json.dumps([parts, tm, video_fps, control_hz, nonfinite]).encode()).hexdigest()


def _ingest_one(args) -> dict:
    """Worker: ingest one file, save its episodes, return its done-record."""
    path, out, topic_map, video_fps, control_hz, nonfinite = args
    path, out = Path(path), Path(out)
    identity = input_identity(path, topic_map, video_fps, control_hz, nonfinite)
    record = {
        "input": str(path),
        "identity": identity,
        "episodes": [],
        "skipped": None,
        "corrupt": False,  # skipped as a truncated or corrupt file
        "notes": [],
        "segments_skipped": [],
        "nonfinite": [],
    }
    try:
        tm = _topic_map_for(path, topic_map) if _mapped(path) else None
        result = ingest.ingest_file(path, tm, video_fps, control_hz, nonfinite=nonfinite)
        key = _input_key(path)[:6]
        for ep in result.episodes:
            ep.episode_id = f"{ep.episode_id}-{key}"
            episode_files.save_episode(out, ep)
            record["episodes"].append(f"{ep.source}/{ep.episode_id}")
        record["notes"] = result.notes
        record["segments_skipped"] = result.segments_skipped
        record["nonfinite"] = result.nonfinite
    except CorruptFileError as e:
        record["skipped"], record["corrupt"] = str(e), True
    except (IngestError, TopicMapError) as e:
        record["skipped"] = str(e)
    except Exception as e:  # noqa: BLE001 a bad file of any kind must never stop the corpus run; report it
        record["skipped"] = f"{path}: unexpected {type(e).__name__}: {e}"
    done = out / "_done" / f"{_input_key(path)}.json"
    done.parent.mkdir(parents=True, exist_ok=True)
    tmp = done.with_name(done.name + ".tmp")
    tmp.write_text(json.dumps(record))
    os.replace(tmp, done)
    return record


def run_ingest(
    inputs: list[str | Path],
    out: str | Path,
    *,
    topic_map: str | None = None,
    workers: int = 1,
    num_shards: int = 1,
    shard_index: int = 0,
    video_fps: float = 20.0,
    control_hz: float = 30.0,
    nonfinite: str = "mask",
    progress: bool = True,
) -> Summary:
    """Raw files -> `<out>/<source>/<episode_id>.npz` (see episode_files).

    nonfinite: `mask` | `split` | `skip`, what ingest does with NaN/inf state or action
    samples (data_pipeline.ingest); every affected episode is named in `Summary.nonfinite`.
    The topic maps are checked first (`check_topic_maps`): a bad one raises TopicMapError
    before any input is read."""
    if nonfinite not in ingest.NONFINITE_POLICIES:
        raise ValueError(f"nonfinite={nonfinite!r} is not one of {ingest.NONFINITE_POLICIES}")
    files = _slice(find_inputs(inputs), num_shards, shard_index)
    check_topic_maps(files, topic_map)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = Summary()
    todo = []
    for f in files:
        done = out / "_done" / f"{_input_key(f)}.json"
        old = json.loads(done.read_text()) if done.exists() else None
        if (
            old is not None
            and not old["skipped"]
            and old.get("identity") == input_identity(f, topic_map, video_fps, control_hz, nonfinite)
        ):
            summary.files_already_done += 1
            continue
        if old is not None:  # skipped before, or the input changed: ingest again, replacing its episodes
            for rel in old["episodes"]:
                (out / f"{rel}.npz").unlink(missing_ok=True)
            done.unlink()
            summary.files_redone += 1
        todo.append((str(f), str(out), topic_map, video_fps, control_hz, nonfinite))
    if workers > 1 and len(todo) > 1:
        # spawn: never fork a process that may hold JAX/XLA threads; the workers exit when
        # this process dies (kill -9 included) instead of ingesting on as orphans
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=context, initializer=exit_with_parent) as pool:
            records = list(_progress(pool.map(_ingest_one, todo), len(todo), "ingest", progress))
    else:
        records = [_ingest_one(t) for t in _progress(todo, len(todo), "ingest", progress)]
    for r in records:
        summary.files_read += 1
        if r["skipped"]:
            log.warning("skipped %s", r["skipped"])
            summary.files_skipped.append(
                {"path": r["input"], "reason": r["skipped"], "corrupt": r.get("corrupt", False)}
            )
        summary.episodes_written += len(r["episodes"])
        summary.notes.extend(r["notes"])
        summary.segments_skipped.extend(r.get("segments_skipped", []))
        summary.nonfinite.extend(r.get("nonfinite", []))
    (out / f"ingest-summary-{shard_index:05d}-of-{num_shards:05d}.json").write_text(
        json.dumps(summary.to_json(), indent=1)
    )
    return summary


# ----------------------------------------------------------------------------------------
# build
# ----------------------------------------------------------------------------------------


def make_encoder(spec: str):
    """'pixel-pool[:z]' | 'vae-tiny[:seed]' (random-weight tiny Wan VAE) | 'vae:<dir>' (a VAE
    converted by `tau0 convert-vae`: its orbax params + config.json, e.g. the real Wan2.2 VAE)."""
    name, _, arg = spec.partition(":")
    if name == "pixel-pool":
        return encode.PixelPoolEncoder(int(arg) if arg else 8)
    if name == "vae-tiny":
        return encode.VAEEncoder.tiny(int(arg) if arg else 0)
    if name == "vae":
        if not arg or not (Path(arg) / "config.json").is_file():
            raise ValueError(
                f"encoder {spec!r}: {arg or '<empty>'} is not a `tau0 convert-vae` output "
                "directory (expected config.json and params/ in it)"
            )
        cfg = vae_convert.load_config(arg)
        # host copies: the encoder replicates them over the devices it shards the batch on
        params = jax.tree.map(np.asarray, vae_convert.load_params(arg, cfg))
        return encode.VAEEncoder(cfg, params)
    raise ValueError(f"unknown encoder {spec!r}: use pixel-pool[:z], vae-tiny[:seed] or vae:<convert-vae dir>")


def make_text_encoder(spec: str):
    """'hash[:dim]' | 'umt5-tiny[:dim]' (random weights) | 'umt5:<local checkpoint dir>'."""
    name, _, arg = spec.partition(":")
    if name == "hash":
        return text.HashTextEncoder(int(arg) if arg else 24)
    if name == "umt5-tiny":
        return text.UMT5TextEncoder.tiny_random(int(arg) if arg else 24)
    if name == "umt5":
        return text.UMT5TextEncoder.from_pretrained(arg)
    raise ValueError(f"unknown text encoder {spec!r}: use hash[:dim], umt5-tiny[:dim] or umt5:<dir>")


def plan_shards(
    paths: list[Path], episodes_per_shard: int, num_shards: int, shard_index: int
) -> list[tuple[str, list[Path]]]:
    """(shard file name, its episode files) for this slice: per source, consecutive groups."""
    mine = _slice(paths, num_shards, shard_index)
    by_source: dict[str, list[Path]] = {}
    for f in mine:
        by_source.setdefault(f.parent.name, []).append(f)
    return [
        (shard_name(source, shard_index, num_shards, k // episodes_per_shard), files[k : k + episodes_per_shard])
        for source, files in sorted(by_source.items())
        for k in range(0, len(files), episodes_per_shard)
    ]


def build_record(encoder: str, text_encoder: str, view_sizes: dict[str, tuple[int, int]] | None) -> dict:
    """What encodes a shard set: the encoder specs (a `vae-tiny:<seed>` spec names its seed),
    for a `vae:<dir>` / `umt5:<dir>` spec the identity of the weight files (path, size and
    modification time of each), and the pixel size each view is resized to."""

    def files_identity(spec: str) -> list | None:
        name, _, arg = spec.partition(":")
        if name not in ("vae", "umt5") or not arg or not Path(arg).is_dir():
            return None
        return [
            [str(q.relative_to(arg)), q.stat().st_size, q.stat().st_mtime_ns]
            for q in sorted(Path(arg).rglob("*"))
            if q.is_file()
        ]

    return {
        "encoder": encoder,
        "encoder_files": files_identity(encoder),
        "text_encoder": text_encoder,
        "text_encoder_files": files_identity(text_encoder),
        "view_sizes": {v: list(s) for v, s in sorted((view_sizes or {}).items())},
    }


def run_build(
    episodes_dir: str | Path,
    out: str | Path,
    *,
    encoder: str = "vae-tiny",
    text_encoder: str = "hash",
    episodes_per_shard: int = 64,
    latents_per_record: int = 64,
    num_shards: int = 1,
    shard_index: int = 0,
    view_sizes: dict[str, tuple[int, int]] | None = None,
    encode_batch: int = 8,
    finalize: bool | None = None,
    progress: bool = True,
    max_shards: int | None = None,
) -> Summary:
    """Episodes -> labelled, encoded shards (+ index.json and stats.json when finalizing).

    finalize: merge manifests and compute stats at the end (default: when num_shards == 1).
    max_shards: stop after writing this many shards (to test interruption and resume).
    progress: a bar counting episodes (those of finished shards at once, the others as
    each is encoded). Every episode whose state or actions hold values that stats.json
    leaves out as non-finite (`stats.describe_nonfinite`) is named in `Summary.nonfinite`.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shards.check_build_record(out, build_record(encoder, text_encoder, view_sizes))
    files = episode_files.list_episode_files(episodes_dir)
    plan = plan_shards(files, episodes_per_shard, num_shards, shard_index)
    summary = Summary()
    enc = txt = None
    interrupted = False
    bar = tqdm(total=sum(len(group) for _, group in plan), desc="build", unit="episode", disable=not progress)
    for name, group in plan:
        path = out / name
        inputs = sorted(str(Path(f).relative_to(episodes_dir)) for f in group)
        if shards.is_finished(path):
            recorded = json.loads(shards.manifest_path(path).read_text()).get("inputs", [])
            if recorded != inputs:
                raise shards.ShardError(
                    f"{path}: finished shard was built from other episodes "
                    f"({len(recorded)} vs {len(inputs)} now); build into a fresh directory"
                )
            summary.shards_skipped += 1
            bar.update(len(group))
            continue
        if max_shards is not None and summary.shards_written >= max_shards:
            interrupted = True
            break
        if enc is None or txt is None:  # built on the first shard to write, not for a finished set
            enc, txt = make_encoder(encoder), text.TextCache(make_text_encoder(text_encoder), out / "_text_cache")
        eps = []
        for f in group:
            summary.files_read += 1
            try:
                ep = episode_files.load_episode(f)
            except shards.ShardError as e:
                summary.files_skipped.append({"path": str(f), "reason": str(e)})
                bar.update(1)
                continue
            eps.append(ep)
            what = stats.describe_nonfinite(ep)
            if what:
                summary.nonfinite.append(
                    f"{f}: episode {ep.episode_id}: {what}: left out of stats.json (counted in its `nonfinite`); "
                    "the loader refuses the windows that read them"
                )
        for ep in eps:
            labels.label_episode(ep)
        encode.encode_episodes(
            eps, enc, view_sizes=view_sizes, batch_size=encode_batch, on_episode=lambda _: bar.update(1)
        )
        table = txt.assign(eps)
        shards.write_shard(
            path, eps, table, inputs=inputs, latents_per_record=latents_per_record, encoder_name=txt.encoder.name
        )
        summary.shards_written += 1
        summary.episodes_written += len(eps)
    bar.close()
    if not interrupted and (finalize if finalize is not None else num_shards == 1):
        shards.finalize(out)
    return summary


# ----------------------------------------------------------------------------------------
# inspect
# ----------------------------------------------------------------------------------------


def inspect(directory: str | Path) -> dict:
    """Hours and episodes per source and embodiment, label coverage, texts, bytes on disk."""
    ss = ShardSet.open(directory)
    rows: dict[str, dict] = {}
    for ref in ss.episodes:
        for key in (f"source={ref.source}", f"embodiment={ref.embodiment}"):
            r = rows.setdefault(key, {"episodes": 0, "hours": 0.0, "labelled": 0, "latent_frames": 0})
            r["episodes"] += 1
            r["hours"] += ref.duration_s / 3600
            r["labelled"] += int(ref.has_rewards)
            r["latent_frames"] += ref.num_latents * len(ref.views)
    disk = sum(p.stat().st_size for p in Path(directory).glob("*.array_record"))
    lat_frames = sum(r["latent_frames"] for k, r in rows.items() if k.startswith("source="))
    return {
        "directory": str(directory),
        "episodes": len(ss.episodes),
        "views": list(ss.views),
        "latent_shape": list(ss.latent_shape or []),
        "texts": len(ss.texts),
        "rows": rows,
        "shard_bytes": disk,
        "bytes_per_latent_frame_per_view": disk / max(lat_frames, 1),
        "latent_payload_bytes_per_frame_per_view": int(np.prod(ss.latent_shape or (0,))) * 2,
        "has_stats": ss.stats is not None,
    }


def format_inspect(info: dict) -> str:
    lines = [
        (
            f"{info['directory']}: {info['episodes']} episodes, views {info['views']}, latent "
            f"{info['latent_shape']}, {info['texts']} distinct instructions, "
            f"{info['shard_bytes'] / 1e6:.2f} MB ({info['bytes_per_latent_frame_per_view']:.0f} B on disk per "
            f"latent frame per view, {info['latent_payload_bytes_per_frame_per_view']} B of it latent payload), "
            f"stats: {'yes' if info['has_stats'] else 'no'}"
        ),
        f"{'':24}{'episodes':>9}{'hours':>10}{'labelled':>10}",
    ]
    for k, r in sorted(info["rows"].items()):
        cov = r["labelled"] / max(r["episodes"], 1)
        lines.append(f"{k:24}{r['episodes']:>9}{r['hours']:>10.4f}{cov:>9.0%}")
    return "\n".join(lines)
