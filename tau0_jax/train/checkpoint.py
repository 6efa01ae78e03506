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

A step that is listed but does not restore (a file deleted or truncated afterwards, a lost
manifest) is reported with its path and moved aside to `<run_dir>/corrupt_checkpoints/`
(so a later save of the same step cannot collide with it), and the run resumes from the
newest step that restores (`restore_latest_intact`); with none intact the error names each
step tried.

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
import orbax.checkpoint as ocp
from etils import epath
from jax.experimental import multihost_utils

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


class CheckpointError(RuntimeError):
    """No checkpoint of a run restores; the message names each step tried and why."""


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

    def restore_latest_intact(self, abstract_state: TrainState, log=print) -> Restored:
        """`restore` of the newest step that restores; the broken newer ones are reported and
        moved aside (by process 0). Raises CheckpointError naming every step tried when
        none restores."""
        failures = []
        for step in sorted(self.all_steps(), reverse=True):
            try:
                return self.restore(abstract_state, step)
            except Exception as e:  # noqa: BLE001 - orbax/tensorstore raise many kinds; each is reported
                path = self.directory / str(step)
                failures.append(f"{path}: {type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}")
                log(f"checkpoint {path} does not restore ({failures[-1].split(': ', 1)[1]}); moving it aside")
                self._move_aside(step)
        raise CheckpointError(f"no intact checkpoint in {self.directory}; tried: " + "; ".join(failures))

    def _move_aside(self, step: int) -> None:
        if jax.process_index() == 0:
            aside = self.directory.parent / "corrupt_checkpoints"
            aside.mkdir(parents=True, exist_ok=True)
            shutil.move(str(self.directory / str(step)), str(aside / f"{step}-{time.strftime('%Y%m%dT%H%M%S')}"))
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
