"""Checkpoints of a training run: orbax `CheckpointManager` (async, keep-N) over five items.

    <run_dir>/checkpoints/<step>/
        params/   the params pytree (orbax PyTree; `init_from` of a later run reads only this)
        train/    step, rng, skipped and the optimiser-state leaves (flattened: optax states
                  hold empty NamedTuples that need no files)
        data/     the loader iterator state, one `process_<i>-of-<n>.json` per process
        config/   the ExperimentConfig as JSON (tau0_jax.configs.to_dict)
        stats/    normalisation statistics from the data pipeline (JSON)

Orbax writes each step to a temporary directory and renames it when every item is
complete, so after a `kill -9` the latest listed step is always a complete checkpoint.
Arrays are restored straight into their shardings (the restore target carries them).

Resuming (`restore_latest_intact`) first reads what the newest step records without
restoring any array (`read_saved`: the config and stats items, the shape and dtype of every
stored array), so a step that cannot or must not continue this run is refused with a
ConfigError and nothing moved: arrays of other shapes (`check_array_shapes`; no flag
resumes those), or whatever the caller's `check` refuses (a changed config, rebuilt shards).
A step that is listed but does not restore (a file deleted or truncated afterwards, a lost
manifest, a loader state that does not apply to the data source) is reported with its path
and moved aside to `<run_dir>/corrupt_checkpoints/` (so a later save of the same step cannot
collide with it), and the run resumes from the newest step that restores; with none intact
the error names each step tried.

Async saves: `save` returns once the arrays are copied off the devices and the files are
written in the background. At most one save is in flight: `save` first waits for the
previous one to commit (explicitly, not relying on orbax doing so), so the steps a crash can
lose are bounded (docs/training.md#checkpoints: fewer than 2 x checkpoint_every). Each
commit is reported, by process 0, as `checkpoint <step> committed in <s> s (<s> s blocking
training)` as soon as it happens (a watcher thread waits for it), and recorded in
`Checkpointer.commits`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import threading
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath
from jax.experimental import multihost_utils

from tau0_jax.configs import ConfigError
from tau0_jax.models import params as P
from tau0_jax.train.state import TrainState

# ----------------------------------------------------------------------------------------
# Per-process iterator state (the same file layout as grain's own orbax handler)
# ----------------------------------------------------------------------------------------


def _process_file(directory: epath.Path) -> epath.Path:
    return directory / f"process_{jax.process_index()}-of-{jax.process_count()}.json"


class DataStateHandler(ocp.CheckpointHandler):
    """Saves/restores this process's iterator state (a JSON-able dict, or bytes)."""

    def save(self, directory: epath.Path, args: DataStateSave) -> None:
        state = args.state
        payload = {"bytes": state.decode()} if isinstance(state, bytes) else {"dict": state}
        _process_file(directory).write_text(json.dumps(payload, indent=1))

    def restore(self, directory: epath.Path, args: DataStateRestore | None = None) -> Any:
        path = _process_file(directory)
        if path.exists():
            payload = json.loads(path.read_text())
        else:  # written by another process count: usable only if every process saved the same state
            files = sorted(directory.glob("process_*-of-*.json"))
            payloads = [json.loads(f.read_text()) for f in files]
            if not payloads or any(p != payloads[0] for p in payloads):
                raise FileNotFoundError(
                    f"{path}: no iterator state for this process, and the states of the processes that "
                    f"wrote this checkpoint ({[f.name for f in files]}) differ: resume with the same "
                    f"process count"
                )
            payload = payloads[0]
        return payload["bytes"].encode() if "bytes" in payload else payload["dict"]


@ocp.args.register_with_handler(DataStateHandler, for_save=True)
@dataclasses.dataclass
class DataStateSave(ocp.args.CheckpointArgs):
    state: Any


@ocp.args.register_with_handler(DataStateHandler, for_restore=True)
@dataclasses.dataclass
class DataStateRestore(ocp.args.CheckpointArgs):
    """Restore this process's data-iterator state (no arguments: the file is chosen by process index)."""


# ----------------------------------------------------------------------------------------
# The run's checkpoint manager
# ----------------------------------------------------------------------------------------


def _train_item(state: TrainState) -> dict:
    leaves = jax.tree.leaves(state.opt_state)
    return {
        "step": state.step,
        "rng": state.rng,
        "skipped": state.skipped,
        "opt_state": {str(i): x for i, x in enumerate(leaves)},
    }


@dataclasses.dataclass
class Restored:
    state: TrainState
    data_state: Any
    config: dict
    stats: dict
    step: int


@dataclasses.dataclass
class SavedStep:
    """What one checkpoint step records of its run, read without restoring any array."""

    step: int
    path: epath.Path
    config: dict  # the ExperimentConfig as JSON
    stats: dict  # the data source's stats() (normalisation statistics, shard build records)
    params: dict[str, tuple[tuple[int, ...], str]]  # '/'-joined parameter path -> (shape, dtype)
    opt_state: list[tuple[tuple[int, ...], str]]  # (shape, dtype) of each optimiser-state leaf, in order


# how one step's restore went (`Checkpointer._try_restore`), ordered: the worst over processes wins
_INTACT, _DATA_STATE_DOES_NOT_APPLY, _BROKEN = 0, 1, 2


class CheckpointError(RuntimeError):
    """No checkpoint of a run restores; the message names each step tried and why."""


def _describe(e: BaseException) -> str:
    """`Type: first line of the message` (orbax and tensorstore messages run long)."""
    text = str(e).splitlines()[0][:300] if str(e) else ""
    return f"{type(e).__name__}: {text}"


def _shape_dtype(tree: Any) -> dict[str, tuple[tuple[int, ...], str]]:
    """'/'-joined path -> (shape, dtype) of every array leaf (abstract arrays or orbax metadata)."""
    return {k: (tuple(v.shape), str(v.dtype)) for k, v in P.flatten(tree).items()}


def check_array_shapes(saved: SavedStep, abstract_state: TrainState, log: Callable[[str], None] = print) -> None:
    """Refuse, with a ConfigError naming each parameter (its shape in the checkpoint and
    now), a checkpoint whose parameters or optimiser state have other shapes than
    `abstract_state`, or parameters it lacks or has in excess: orbax restores an array only
    into its stored shape, so no flag (not --allow-config-change) resumes such a run.
    Parameters stored in another dtype are logged: orbax casts them on restore."""
    now = _shape_dtype(abstract_state.params)
    problems = []
    for name in sorted(set(saved.params) | set(now)):
        old, new = saved.params.get(name), now.get(name)
        if old is None:
            problems.append(f"{name}: not in the checkpoint, {new[0] if new else None} now")
        elif new is None:
            problems.append(f"{name}: {old[0]} in the checkpoint, not in the model now")
        elif old[0] != new[0]:
            problems.append(f"{name}: {old[0]} in the checkpoint, {new[0]} now")
    opt_now = [(tuple(x.shape), str(x.dtype)) for x in jax.tree.leaves(abstract_state.opt_state)]
    if not problems and len(opt_now) != len(saved.opt_state):
        problems.append(
            f"optimiser state: {len(saved.opt_state)} arrays in the checkpoint, {len(opt_now)} now "
            "(optimizer.freeze_patterns / train_patterns decide which parameters have Adam moments)"
        )
    elif not problems:
        problems += [
            f"optimiser state array {i}: {old[0]} in the checkpoint, {new[0]} now"
            for i, (old, new) in enumerate(zip(saved.opt_state, opt_now, strict=True))
            if old[0] != new[0]
        ]
    if problems:
        shown = "; ".join(problems[:10]) + (f"; and {len(problems) - 10} more" if len(problems) > 10 else "")
        raise ConfigError(
            f"{saved.path} holds arrays of other shapes than this run's model and optimiser (checkpoint, now): "
            f"{shown}. A shape change cannot resume, not even with --allow-config-change: undo the change, "
            "or train the new shapes in a new train.run_dir"
        )
    casts = [f"{k}: {saved.params[k][1]} -> {v[1]}" for k, v in now.items() if saved.params[k][1] != v[1]]
    if casts:
        log(
            f"resume: {len(casts)} parameter(s) of {saved.path} are stored in another dtype and cast on restore "
            f"({'; '.join(casts[:3])}{'; ...' if len(casts) > 3 else ''})"
        )


def _print(message: str) -> None:
    print(message, flush=True)


class Checkpointer:
    """Keep-N async checkpoints of train state + iterator state + config + stats.

    At most one save is in flight; each commit is reported through `log` (process 0) and
    appended to `commits` as {"step", "seconds" (save call to commit), "blocking_s" (the
    part the training loop waited in `save`), "waited_s" (waiting for the previous save)}."""

    ITEMS = ("params", "train", "data", "config", "stats")

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        keep: int = 3,
        async_checkpointing: bool = True,
        log: Callable[[str], None] = _print,
    ):
        self.directory = epath.Path(directory).absolute()
        self.async_checkpointing = async_checkpointing
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=async_checkpointing
        )
        self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=self.ITEMS)
        self.log = log
        self.commits: list[dict] = []
        self.max_in_flight = 0  # the most saves ever in flight at once (1 by construction)
        self._in_flight = 0
        self._lock = threading.Lock()
        self._watcher: threading.Thread | None = None

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def save(
        self, state: TrainState, *, data_state: Any, config: dict, stats: dict | None = None, force: bool = True
    ) -> bool:
        step = int(jax.device_get(state.step))
        args = ocp.args.Composite(
            params=ocp.args.StandardSave(state.params),
            train=ocp.args.StandardSave(_train_item(state)),
            data=DataStateSave(data_state),
            config=ocp.args.JsonSave(config),
            stats=ocp.args.JsonSave(stats or {}),
        )
        waited = time.perf_counter()
        self.wait()  # the previous save commits before this one starts: at most one in flight
        start = time.perf_counter()
        waited = start - waited
        with self._lock:
            self._in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self._in_flight)
        try:
            saved = self.manager.save(step, args=args, force=force)
        except BaseException:
            with self._lock:
                self._in_flight -= 1
            raise
        blocking = time.perf_counter() - start
        if not saved:
            with self._lock:
                self._in_flight -= 1
        elif self.async_checkpointing:
            self._watcher = threading.Thread(
                target=self._watch, args=(step, start, blocking, waited), name=f"tau0 checkpoint {step}", daemon=True
            )
            self._watcher.start()
        else:
            self._committed(step, start, blocking, waited)
        return saved

    def _watch(self, step: int, start: float, blocking: float, waited: float) -> None:
        """Watcher thread: wait for the save to commit, then report it. A failed save is
        reported here and raised again by the next `wait` / `save` / `close` (orbax keeps it)."""
        try:
            self.manager.wait_until_finished()  # orbax lets several threads wait on one save
        except BaseException as e:  # noqa: BLE001 - re-raised in the training thread by its next wait
            with self._lock:
                self._in_flight -= 1
            if jax.process_index() == 0:
                self.log(f"checkpoint {step} did not commit: {type(e).__name__}: {e}")
            return
        self._committed(step, start, blocking, waited)

    def _committed(self, step: int, start: float, blocking: float, waited: float) -> None:
        seconds = time.perf_counter() - start
        with self._lock:
            self._in_flight -= 1
            self.commits.append({"step": step, "seconds": seconds, "blocking_s": blocking, "waited_s": waited})
        if jax.process_index() == 0:
            self.log(
                f"checkpoint {step} committed in {seconds:.2f} s ({blocking:.2f} s blocking training"
                + (f", after waiting {waited:.2f} s for the previous save)" if waited >= 0.01 else ")")
            )

    def restore(self, abstract_state: TrainState, step: int | None = None) -> Restored:
        """Restore into the shardings carried by `abstract_state` (see state.abstract_sharded_state)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no complete checkpoint in {self.directory}")
        out = self.manager.restore(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardRestore(abstract_state.params),
                train=ocp.args.StandardRestore(_train_item(abstract_state)),
                data=DataStateRestore(),
                config=ocp.args.JsonRestore(),
                stats=ocp.args.JsonRestore(),
            ),
        )
        train = out["train"]
        treedef = jax.tree.structure(abstract_state.opt_state)
        opt_leaves = [train["opt_state"][str(i)] for i in range(treedef.num_leaves)]
        state = TrainState(
            step=train["step"],
            params=out["params"],
            opt_state=jax.tree.unflatten(treedef, opt_leaves),
            rng=train["rng"],
            skipped=train["skipped"],
        )
        return Restored(state=state, data_state=out["data"], config=out["config"], stats=out["stats"] or {}, step=step)

    def read_saved(self, step: int) -> SavedStep:
        """What `step` records, without restoring an array: its config and stats items and the
        shape and dtype of every stored array (orbax's array metadata)."""
        path = self.directory / str(step)
        items = self.manager.restore(
            step, args=ocp.args.Composite(config=ocp.args.JsonRestore(), stats=ocp.args.JsonRestore())
        )
        handler = ocp.StandardCheckpointHandler()
        try:
            params = _shape_dtype(handler.metadata(path / "params").tree)
            train = handler.metadata(path / "train").tree
        finally:
            handler.close()
        opt_state = _shape_dtype(train["opt_state"])
        return SavedStep(
            step=step,
            path=path,
            config=items["config"],
            stats=items["stats"] or {},
            params=params,
            opt_state=[opt_state[str(i)] for i in range(len(opt_state))],
        )

    def restore_latest_intact(
        self,
        abstract_state: TrainState,
        log: Callable[[str], None] = print,
        *,
        check: Callable[[SavedStep], None] | None = None,
        validate: Callable[[Restored], None] | None = None,
    ) -> Restored:
        """`restore` of the newest step that restores. Each step, newest first:

        1. `read_saved(step)`; a step that cannot be read is broken;
        2. refuse what cannot or must not resume this run, before anything is restored and
           with nothing moved: `check_array_shapes`, then `check(saved)` (ConfigError);
        3. `restore`, then `validate(restored)` (the loop applies the loader state to its data
           source there): an error other than a ConfigError marks the step broken.

        Broken steps are reported and moved aside to `corrupt_checkpoints/` (by process 0). A
        step whose loader state does not apply is moved aside only once an older step's does:
        when none applies, the data source and the checkpoints disagree (a data config
        change), and those steps stay. Raises CheckpointError naming every step tried when
        none restores."""
        failures: list[str] = []
        unapplied: list[int] = []  # steps whose loader state did not apply, not moved aside yet
        for step in sorted(self.all_steps(), reverse=True):
            path = self.directory / str(step)
            restored, failure, outcome = self._try_restore(step, abstract_state, log, check, validate)
            outcome = self._worst_over_processes(outcome)  # every process decides alike
            if outcome == _INTACT and restored is not None:
                for earlier in unapplied:
                    log(
                        f"checkpoint {self.directory / str(earlier)}: moving it aside (its loader state does not apply)"
                    )
                    self._move_aside(earlier)
                return restored
            failure = failure or "it does not restore on another process (see that process's output)"
            failures.append(f"{path}: {failure}")
            if outcome == _DATA_STATE_DOES_NOT_APPLY:
                log(f"checkpoint {path} does not restore ({failure}); trying the previous step")
                unapplied.append(step)
            else:
                log(f"checkpoint {path} does not restore ({failure}); moving it aside")
                self._move_aside(step)
        kept = (
            f". Steps {unapplied} stay in {self.directory}: their loader states do not apply to this run's "
            "data source (has the data config changed?)"
            if unapplied
            else ""
        )
        moved = (
            f". The unrestorable steps are in {self.aside_directory}: a rerun refuses to start again from "
            "step 0 unless --set train.restart_from_scratch=true"
            if len(unapplied) < len(failures)
            else ""
        )
        raise CheckpointError(f"no intact checkpoint in {self.directory}; tried: " + "; ".join(failures) + kept + moved)

    def _try_restore(
        self,
        step: int,
        abstract_state: TrainState,
        log: Callable[[str], None],
        check: Callable[[SavedStep], None] | None,
        validate: Callable[[Restored], None] | None,
    ) -> tuple[Restored | None, str | None, int]:
        """(restored, None, _INTACT), or (None, why it does not restore, _BROKEN or
        _DATA_STATE_DOES_NOT_APPLY); the refusals of `check_array_shapes` / `check` raise."""
        try:
            saved = self.read_saved(step)
        except Exception as e:  # noqa: BLE001 - orbax/tensorstore raise many kinds; each is reported
            return None, _describe(e), _BROKEN
        check_array_shapes(saved, abstract_state, log)
        if check is not None:
            check(saved)
        try:
            restored = self.restore(abstract_state, step)
        except Exception as e:  # noqa: BLE001
            return None, _describe(e), _BROKEN
        if validate is not None:
            try:
                validate(restored)
            except ConfigError:
                raise
            except Exception as e:  # noqa: BLE001 - a loader state that parses but does not apply
                why = f"its loader state {self._data_file(step)} does not apply: {_describe(e)}"
                return None, why, _DATA_STATE_DOES_NOT_APPLY
        return restored, None, _INTACT

    @staticmethod
    def _worst_over_processes(outcome: int) -> int:
        if jax.process_count() == 1:
            return outcome
        return int(np.max(multihost_utils.process_allgather(np.int32(outcome))))

    def _data_file(self, step: int) -> epath.Path:
        """The loader-state file of this process in `step` (the data/ item when it has none)."""
        data = self.directory / str(step) / "data"
        return _process_file(data) if _process_file(data).exists() else data

    @property
    def aside_directory(self) -> epath.Path:
        """Where steps that do not restore are moved: `<run_dir>/corrupt_checkpoints/`."""
        return self.directory.parent / "corrupt_checkpoints"

    def _move_aside(self, step: int) -> None:
        if jax.process_index() == 0:
            self.aside_directory.mkdir(parents=True, exist_ok=True)
            target = self.aside_directory / f"{step}-{time.strftime('%Y%m%dT%H%M%S')}"
            shutil.move(str(self.directory / str(step)), str(target))
        if jax.process_count() > 1:
            # every process moves on only after process 0 moved the step aside
            multihost_utils.sync_global_devices(f"tau0 checkpoint {step} moved aside")
        self.manager.reload()

    def wait(self) -> None:
        """Block until the save in flight (if any) has committed and been reported."""
        self.manager.wait_until_finished()
        if self._watcher is not None:
            self._watcher.join()
            self._watcher = None

    def close(self) -> None:
        self.wait()
        self.manager.close()


def _params_dir(path: str | os.PathLike) -> tuple[epath.Path, bool]:
    """(the orbax params directory `path` names, whether it is a training run's params)."""
    path = epath.Path(path).absolute()
    if not path.exists():
        raise FileNotFoundError(f"init checkpoint {path} does not exist")
    if (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if (path / "params").is_dir():  # one step of a run (config/ and stats/ items beside it), or
        # what `tau0 convert-wan` writes (params/ + config.json): a plain params tree
        return path / "params", (path / "config").is_dir() or (path / "stats").is_dir()
    if any(p.name.isdigit() for p in path.iterdir()):  # a run's checkpoints dir
        reader = ocp.CheckpointManager(path, options=ocp.CheckpointManagerOptions(read_only=True))
        steps = reader.all_steps()
        reader.close()
        if not steps:
            raise FileNotFoundError(f"{path}: no complete checkpoint")
        return path / str(max(steps)) / "params", True
    return path, False


def restore_params(path: str | os.PathLike, abstract_params: Any) -> Any:
    """Params for initialisation from `path`, restored into the shardings of `abstract_params`.

    `path` is one of: a run dir (`<run>/checkpoints/` inside: its latest step), a checkpoints
    dir, one step dir of it (`.../checkpoints/1000`), or a plain orbax PyTree checkpoint of
    a params tree (e.g. a converted Wan checkpoint written with `ocp.StandardCheckpointer`).
    """
    path, _ = _params_dir(path)
    with ocp.StandardCheckpointer() as ckptr:
        try:
            return ckptr.restore(path, abstract_params)
        except (ValueError, KeyError) as e:
            raise ValueError(f"{path}: parameters do not match the model's: {e}") from e


def restore_video_params(path: str | os.PathLike, abstract_video: Any) -> Any:
    """The video branch for `train.init_video_from`: from a converted Wan checkpoint (a plain
    params tree) or from a VAM/ACVS training run (or one of its steps), whose `params["video"]`
    alone is read (orbax partial restore), so ACVS can start from the VAM backbone (the
    paper's shared backbone) without reading the action branch."""
    path, is_run = _params_dir(path)
    if not is_run:
        return restore_params(path, abstract_video)
    restore_args = ocp.checkpoint_utils.construct_restore_args(abstract_video)
    with ocp.PyTreeCheckpointer() as ckptr:
        try:
            tree = ckptr.restore(
                path,
                args=ocp.args.PyTreeRestore(
                    item={"video": abstract_video}, restore_args={"video": restore_args}, partial_restore=True
                ),
            )
        except (ValueError, KeyError) as e:
            raise ValueError(f"{path}: its params['video'] do not match the model's video branch: {e}") from e
    return tree["video"]
