"""`python -m data_pipeline ingest` on real MCAP logs: a truncated log named with the byte
where reading stopped and `--strict`, a bad topic map reported once before any input is
read, and no orphaned worker processes after a `kill -9`."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from data_pipeline import ingest, mcap_write, pipeline, synthetic
from data_pipeline.__main__ import main
from data_pipeline.ego import CorruptFileError
from data_pipeline.topic_maps import MAP_DIR, load_topic_map

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    """One real ROS 2 MCAP log of a synthetic episode (3 s, two 64x64 cameras)."""
    path = tmp_path_factory.mktemp("log") / "a.mcap"
    return mcap_write.episode_to_mcap(synthetic.robot_episode(1), path, load_topic_map("synthetic_ros2"))


def _copies(log: Path, directory: Path, n: int) -> Path:
    directory.mkdir(parents=True)
    for i in range(n):
        shutil.copy(log, directory / f"log{i:02d}.mcap")
    return directory


def test_a_truncated_log_names_the_byte_where_reading_stopped(log, tmp_path, capsys):
    raw = _copies(log, tmp_path / "raw", 1)
    data = log.read_bytes()
    cut = raw / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptFileError) as info:
        ingest.ingest_mcap(cut, load_topic_map("synthetic_ros2"))
    message = str(info.value)
    assert message.startswith(f"{cut}: truncated or corrupt MCAP: reading stopped at byte ")
    offset = int(message.split("reading stopped at byte ")[1].split()[0])
    assert 0 < offset < len(data) // 2 and f"of {len(data) // 2}" in message

    argv = ["ingest", str(raw), "--topic-map", "synthetic_ros2", "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "default")]) == 0  # one good log: the default exit
    out = capsys.readouterr().out
    assert "files skipped: 1 (truncated or corrupt: 1)" in out
    assert f"  {cut}: {message}" in out
    assert main([*argv, "--out", str(tmp_path / "strict"), "--strict"]) == 1
    captured = capsys.readouterr()
    assert "files skipped: 1 (truncated or corrupt: 1)" in captured.out
    assert "--strict: 1 of the 2 inputs read was skipped (reasons above)" in captured.err


def test_a_bad_topic_map_is_one_error_before_any_input_is_read(log, tmp_path, capsys, monkeypatch):
    raw = _copies(log, tmp_path / "raw", 4)
    bad_map = tmp_path / "typo.yaml"
    bad_map.write_text((MAP_DIR / "synthetic_ros2.yaml").read_text().replace("  head: ", "  haed: "))

    def no_reading(*args, **kwargs):
        raise AssertionError("an input was read")

    monkeypatch.setattr(pipeline.ingest, "ingest_file", no_reading)
    out = tmp_path / "episodes"
    assert main(["ingest", str(raw), "--out", str(out), "--topic-map", str(bad_map), "--no-progress"]) == 2
    captured = capsys.readouterr()
    # one error line (besides the old flags' warnings and the config they set)
    (line,) = [x for x in captured.err.splitlines() if ": error: " in x]
    assert line.startswith("python -m data_pipeline ingest: error: TopicMapError: ")
    assert f"{bad_map}: cameras: 'haed' is not a view slot" in line
    assert captured.out == "" and not out.exists()
    # a map beside the logs is checked the same way, the wrong value echoed
    local = raw / "topic_map.yaml"
    local.write_text((MAP_DIR / "synthetic_ros2.yaml").read_text().replace("slot: left_gripper,", "slot: gripper,"))
    assert main(["ingest", str(raw), "--out", str(out), "--set", "progress=false"]) == 2
    (line,) = [x for x in capsys.readouterr().err.splitlines() if ": error: " in x]
    assert f"{local}: state: joint_state stream /synthetic/gripper_state: slot 'gripper' is not one of" in line


def _proc_stat(pid: int) -> list[str] | None:
    """The fields of /proc/<pid>/stat after the command name (state first, then ppid)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        stat = _proc_stat(int(entry.name)) if entry.name.isdigit() else None
        if stat is not None and int(stat[1]) == pid:
            out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    stat = _proc_stat(pid)
    return stat is not None and stat[0] != "Z"  # an exited orphan nobody reaped yet is gone


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="lists processes through /proc")
def test_kill_9_of_ingest_leaves_no_worker_processes(log, tmp_path):
    """`ingest --workers 2` killed with SIGKILL once episodes appear: its worker processes and
    multiprocessing's resource tracker (data_pipeline.processes.exit_with_parent) are gone
    within a few seconds instead of ingesting on as orphans."""
    raw = _copies(log, tmp_path / "raw", 40)
    out = tmp_path / "episodes"
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "data_pipeline", "ingest", str(raw), "--out", str(out)]
    cmd += ["--topic-map", "synthetic_ros2", "--workers", "2", "--no-progress"]
    with open(tmp_path / "log.txt", "w") as log_file:
        p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log_file, stderr=subprocess.STDOUT)
    children: list[int] = []
    try:
        deadline = time.monotonic() + 90
        while len(list(out.glob("*/*.npz"))) < 2:
            assert p.poll() is None, f"ingest ended (rc {p.returncode}): {(tmp_path / 'log.txt').read_text()}"
            assert time.monotonic() < deadline, "no episode written in 90 s"
            time.sleep(0.05)
        children = _children(p.pid)
        assert len(children) >= 2  # the two workers (and the resource tracker)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
        deadline = time.monotonic() + 5
        while any(_alive(c) for c in children) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = [c for c in children if _alive(c)]
        written = len(list(out.glob("*/*.npz")))
        time.sleep(1.0)
        assert not left, f"child processes {left} of {children} outlived their killed parent by 5 s"
        assert len(list(out.glob("*/*.npz"))) == written  # nothing is written after the kill
    finally:
        if p.poll() is None:
            p.kill()
        for c in children:
            if _alive(c):
                os.kill(c, signal.SIGKILL)
