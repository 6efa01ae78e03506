"""Training metrics to stdout, a JSONL file and TensorBoard event files; a tqdm bar when the
output is a terminal. Only process 0 writes (every process computes the same values, but
for per-process counters such as the loader's, which the loop sums first: `sum_over_processes`).

    writer = MetricsWriter(run_dir, total_steps=..., tensorboard=True, progress_bar=None)
    writer.write(step, {"loss": 0.3, "video/robot": ...}); writer.close()
"""

from __future__ import annotations

import json
import math
import os
import sys
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from tqdm import tqdm


def throughput(
    *,
    step_time_s: float,
    samples_per_step: int,
    tokens_per_sample: int,
    train_flops_per_sample: float,
    num_devices: int,
    peak_flops_per_device: float,
) -> dict:
    """tokens/s, samples/s, achieved model FLOP/s per device and MFU (analytic model FLOPs)."""
    out = {
        "step_time_s": step_time_s,
        "samples_per_s": samples_per_step / step_time_s,
        "tokens_per_s": samples_per_step * tokens_per_sample / step_time_s,
        "model_flops_per_s_per_device": samples_per_step * train_flops_per_sample / step_time_s / num_devices,
    }
    if peak_flops_per_device > 0:
        out["mfu"] = out["model_flops_per_s_per_device"] / peak_flops_per_device
    return out


_DIGIT = 1 << 30  # counters travel as base-2^30 int32 digits (JAX arrays are 32-bit by default)


def sum_over_processes(counters: dict[str, int]) -> dict[str, int]:
    """Integer counters summed over all processes (a collective: every process calls it with
    the same keys); exact for totals below 2^60. One process: returned unchanged."""
    if jax.process_count() == 1 or not counters:
        return dict(counters)
    keys = sorted(counters)
    values = np.asarray([int(counters[k]) for k in keys], np.int64)
    if (values < 0).any():
        raise ValueError(
            f"sum_over_processes takes non-negative counters, got {dict(zip(keys, values.tolist(), strict=True))}"
        )
    digits = np.stack([values // _DIGIT, values % _DIGIT]).astype(np.int32)
    gathered = np.asarray(multihost_utils.process_allgather(digits)).astype(np.int64)  # [P, 2, K]
    total = gathered[:, 0].sum(0) * _DIGIT + gathered[:, 1].sum(0)
    return {k: int(v) for k, v in zip(keys, total, strict=True)}


class MetricsFileError(ValueError):
    """A metrics.jsonl line in the middle of the file that is not a logged row; the message
    names the file and the line."""


def read_rows(path: str, log=print) -> list[tuple[int, str]]:
    """(step, line) of every row of a metrics.jsonl. A last line that does not parse was cut
    by a crash during its write: it is dropped with a message naming the file and the bytes.
    Any other line that does not parse is a MetricsFileError naming the file and line number."""
    with open(path, encoding="utf-8") as f:
        lines = [(n, line) for n, line in enumerate(f, 1) if line.strip()]
    rows = []
    for i, (n, line) in enumerate(lines):
        try:
            row = json.loads(line)
            rows.append((int(row["step"]), line if line.endswith("\n") else line + "\n"))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            if i == len(lines) - 1 and isinstance(e, json.JSONDecodeError):
                log(
                    f"{path}: dropped its last line, {len(line.encode())} bytes cut short by a crash during the "
                    f"write: {line[:60]!r}{'...' if len(line) > 60 else ''}"
                )
                break
            why = (
                f"not JSON: {e.msg} at character {e.pos}" if isinstance(e, json.JSONDecodeError) else f"no step: {e!r}"
            )
            raise MetricsFileError(f"{path}: line {n} is not a logged row ({why}); fix or delete that line") from None
    return rows


def drop_rows_after(path: str, step: int, log=print) -> int:
    """Remove the rows of a metrics.jsonl whose step is > `step`, and a last line cut short
    (`read_rows`), atomically; returns how many rows were removed."""
    if not os.path.exists(path):
        return 0
    with open(path, encoding="utf-8") as f:
        original = f.read()
    rows = read_rows(path, log=log)
    keep = [line for s, line in rows if s <= step]
    text = "".join(keep)
    if text != original:
        tmp = path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    return len(rows) - len(keep)


class MetricsWriter:
    def __init__(
        self,
        run_dir: str,
        *,
        total_steps: int,
        tensorboard: bool = True,
        progress_bar: bool | None = None,
        stdout: bool = True,
        start_step: int = 0,
    ):
        """`start_step`: the step the run starts from (0, or the restored checkpoint's step).
        Rows of an existing metrics.jsonl after it were logged by steps a crash undid; they
        are logged again as the steps are replayed, so they are removed here: the file keeps
        one row per step."""
        self.primary = jax.process_index() == 0
        self.stdout = stdout
        # process 0 only: the JSONL file (opened per write, so every logged line is on disk), TB, the bar
        self.jsonl_path: str | None = None
        self.tb = self.bar = None
        if not self.primary:
            return
        os.makedirs(run_dir, exist_ok=True)
        self.jsonl_path = os.path.join(run_dir, "metrics.jsonl")
        self.dropped = drop_rows_after(self.jsonl_path, start_step)
        if self.dropped and stdout:
            print(f"metrics.jsonl: removed {self.dropped} rows after step {start_step} (those steps run again)")
        if tensorboard:
            # tensorboardX (and the protobuf it loads) only for runs that log to TensorBoard
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(os.path.join(run_dir, "tensorboard"))
        if progress_bar is None:
            progress_bar = sys.stdout.isatty()
        if progress_bar:
            self.bar = tqdm(total=total_steps, dynamic_ncols=True)

    def write(self, step: int, metrics: dict[str, Any]) -> None:
        if self.jsonl_path is None:  # not process 0
            return
        values = {k: float(v) for k, v in metrics.items()}
        with open(self.jsonl_path, "a") as f:
            f.write(json.dumps({"step": step, **values}) + "\n")
        if self.tb is not None:
            for k, v in values.items():
                if math.isfinite(v):
                    self.tb.add_scalar(k, v, step)
        if self.bar is not None:
            self.bar.n = step
            self.bar.set_postfix(loss=f"{values.get('loss', float('nan')):.4g}", refresh=False)
            self.bar.refresh()
        elif self.stdout:
            shown = {k: v for k, v in values.items() if "/" not in k}  # per-source terms: JSONL/TB only
            print(f"step {step}: " + " ".join(f"{k}={v:.4g}" for k, v in shown.items()), flush=True)

    def close(self) -> None:
        for f in (self.tb, self.bar):
            if f is not None:
                f.close()
