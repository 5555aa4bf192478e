"""Two tofeval commands writing into one output at once (real processes, ``tofeval.locks``).

A run held mid-way (SIGSTOP once it has persisted a task, so it holds its lock for as long as
the test needs) and a second ``tofeval run`` into the same ``--out``: exit 2 with one line naming
the folder and the holder's pid, and not one file of the first changed; ``--resume`` is refused
the same way while the first lives; ``--wait`` waits its turn and then writes the same bytes in
a folder of its own. ``kill -9`` of the holder frees the lock (its file stays, unlocked) and
``--resume`` finishes the run. The same for ``simulate-set`` (a real second process) and ``fuse``
(the lock held by the test process).
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import time
from pathlib import Path

import pytest
from cli_helpers import TINY_FLOOD_SET
from run_helpers import cli_command, cli_env, result_files, run_cli, small_experiment_toml

NAME = "sweep"
DISTANCES = (0.5, 0.7, 0.9, 1.1, 1.3, 1.5)  # 12 wall tasks: some left when the holder stops


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("locks")
    (d / "sweep.toml").write_text(small_experiment_toml(name=NAME, distances_m=DISTANCES,
                                                        frames=2), encoding="utf-8")
    return d


def _start(work: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(cli_command(*args), cwd=work, env=cli_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)


def _until(ready, proc: subprocess.Popen, what: str, timeout_s: float = 240) -> None:
    deadline = time.monotonic() + timeout_s
    while not ready():
        assert proc.poll() is None, proc.communicate()
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not in {timeout_s:g} s")
        time.sleep(0.01)


def _hold_run(work: Path, out: str) -> subprocess.Popen:
    """``tofeval run`` into ``out``, frozen (SIGSTOP) once it has persisted a task."""
    parent = work / out / NAME
    proc = _start(work, "run", "sweep.toml", "-o", out, "-x", "serial", "-q")
    _until(lambda: any(parent.glob(".*.partial/tasks/sweep/*.json")), proc, "a task file")
    os.kill(proc.pid, signal.SIGSTOP)
    return proc


def _end(*procs: subprocess.Popen | None) -> None:
    for proc in procs:
        if proc is None:
            continue
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGKILL)
        proc.communicate()  # and its pipes closed


def _tree(root: Path) -> dict[str, tuple[int, bytes]]:
    """Every file under ``root`` (its lock file too) with its mtime and bytes."""
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(root.rglob("*")) if p.is_file()}


def _assert_refused(r: subprocess.CompletedProcess, folder: str, pid: int, command: str) -> None:
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr == (f"tofeval: error: {folder}: another tofeval {command} (pid {pid}) is "
                        f"writing here; wait for it{' (--wait)' if command == 'run' else ''} or "
                        "use another --out\n"), r.stderr


def _read_line(proc: subprocess.Popen, timeout_s: float = 120) -> str:
    """The first line ``proc`` writes to stderr (without blocking past ``timeout_s``)."""
    ready, _, _ = select.select([proc.stderr], [], [], timeout_s)
    assert ready, "no line on stderr"
    return proc.stderr.readline().decode()


def _written(err: bytes) -> Path:
    (line,) = [ln for ln in err.decode().splitlines() if ln.startswith("wrote ")]
    return Path(line.removeprefix("wrote "))


def test_a_second_run_is_refused_and_with_wait_runs_after_the_first(work):
    parent = work / "one" / NAME
    a = _hold_run(work, "one")
    b = None
    try:
        before = _tree(work / "one")
        assert ".lock" in {Path(k).name for k in before}
        for extra in ([], ["--resume"]):  # a resume of the live run is refused the same way
            r = run_cli(["run", "sweep.toml", "-o", "one", "-x", "serial", "-q", *extra], work)
            _assert_refused(r, f"one/{NAME}", a.pid, "run")
        b = _start(work, "run", "sweep.toml", "-o", "one", "-x", "serial", "-q", "--wait")
        line = _read_line(b)
        assert line == f"one/{NAME}: waiting for tofeval run (pid {a.pid}) to finish writing " \
                       "here\n", line
        assert _tree(work / "one") == before  # nothing of the first disturbed, nothing new
        os.kill(a.pid, signal.SIGCONT)
        _, err_a = a.communicate(timeout=240)
        assert a.returncode == 0, err_a
        _, err_b = b.communicate(timeout=240)
        assert b.returncode == 0, err_b
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(a.pid, signal.SIGCONT)
        _end(a, b)
    first, second = work / _written(err_a), work / _written(err_b)
    assert first != second and (parent / "latest").resolve() == second.resolve()
    assert result_files(first) == result_files(second)  # the same config, the same bytes
    # the second wrote only after the first had finished: each of its files is newer
    newest_first = max(p.stat().st_mtime_ns for p in first.rglob("*") if p.is_file())
    assert min(p.stat().st_mtime_ns for p in second.rglob("*") if p.is_file()) >= newest_first
    assert not [p for p in parent.rglob("*") if p.name.startswith(".")]  # no lock, no partial


def test_kill_9_of_the_holder_frees_the_lock_and_resume_finishes(work):
    parent = work / "two" / NAME
    a = _hold_run(work, "two")
    try:
        r = run_cli(["run", "sweep.toml", "-o", "two", "-x", "serial", "-q", "--resume"], work)
        _assert_refused(r, f"two/{NAME}", a.pid, "run")
        (partial,) = parent.glob(".*.partial")
        done = len(list((partial / "tasks" / NAME).glob("*.json")))
        assert 1 <= done < 2 * len(DISTANCES)
        os.kill(a.pid, signal.SIGKILL)
        a.wait(timeout=60)
    finally:
        _end(a)
    assert (parent / ".lock").is_file()  # left behind by kill -9, and held by nobody
    r = run_cli(["run", "sweep.toml", "-o", "two", "-x", "serial", "-q", "--resume"], work)
    assert r.returncode == 0, r.stderr
    assert f"resumed {partial.name}: {done} finished task(s) reused" in r.stderr, r.stderr
    final = (parent / "latest").resolve()
    assert len(list((final / "tasks" / NAME).glob("*.json"))) == 2 * len(DISTANCES)
    assert not [p for p in parent.rglob("*") if p.name.startswith(".")]


def test_a_second_simulate_set_into_the_same_folder_is_refused(work):
    # 2 distances x 25 repeats of a 24 x 18 flood camera: about a second of simulation
    (work / "set.toml").write_text(TINY_FLOOD_SET.replace("repeats = 2", "repeats = 25"),
                                   encoding="utf-8")
    lock = work / "sets" / ".s.lock"
    a = _start(work, "simulate-set", "set.toml", "--out", "sets/s", "-q")
    try:
        _until(lambda: lock.is_file() and lock.stat().st_size > 0, a, "the set's lock")
        os.kill(a.pid, signal.SIGSTOP)
        before = _tree(work / "sets")
        r = run_cli(["simulate-set", "set.toml", "--out", "sets/s", "-q"], work)
        _assert_refused(r, "sets/s", a.pid, "simulate-set")
        assert _tree(work / "sets") == before
        os.kill(a.pid, signal.SIGCONT)
        _, err = a.communicate(timeout=240)
        assert a.returncode == 0, err
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(a.pid, signal.SIGCONT)
        _end(a)
    assert sorted(os.listdir(work / "sets")) == ["s"]  # the set, whole; the lock file gone
    r = run_cli(["simulate-set", "set.toml", "--out", "sets/s", "-q", "--overwrite"], work)
    assert r.returncode == 0, r.stderr
    assert sorted(os.listdir(work / "sets")) == ["s"]


def test_a_fuse_onto_a_cloud_being_written_is_refused(work):
    from tofeval.locks import output_lock

    (work / "caps").mkdir()
    (work / "angles.csv").write_text("angle_deg\n0\n", encoding="utf-8")
    with output_lock(work / "fused.ply", "fuse"):
        assert (work / ".fused.ply.lock").is_file()
        r = run_cli(["fuse", "caps", "angles.csv", "--out", "fused.ply", "-q"], work)
        _assert_refused(r, "fused.ply", os.getpid(), "fuse")
        with output_lock(work / "fused.ply", "fuse"):  # re-entrant in the holding process
            pass
        assert (work / ".fused.ply.lock").is_file()
    assert not (work / ".fused.ply.lock").exists()  # removed on release
    assert not (work / "fused.ply").exists()


def test_threads_of_one_process_do_not_share_the_lock(tmp_path):
    """Re-entrant within a thread only: a second thread is refused, or with ``wait`` gets the
    lock once the first releases it (never both inside at once)."""
    import threading

    from tofeval.locks import OutputBusy, folder_lock

    out = tmp_path / "res"
    inside: list[str] = []
    released = threading.Event()
    errors: list[BaseException] = []
    waited: list[str] = []

    def second(wait: bool) -> None:
        try:
            with folder_lock(out, "run", wait=wait, on_wait=waited.append):
                inside.append("second")
                assert released.is_set(), "the second thread got in while the first held it"
        except BaseException as e:  # handed to the main thread
            errors.append(e)

    with folder_lock(out, "run"), folder_lock(out, "run"):  # re-entrant in this thread
        inside.append("first")
        t = threading.Thread(target=second, args=(False,))
        t.start()
        t.join(10)
        assert len(errors) == 1 and isinstance(errors[0], OutputBusy), errors
        assert "another thread of this process" in str(errors[0])
        errors.clear()
        t = threading.Thread(target=second, args=(True,))
        t.start()
        time.sleep(0.3)
        assert inside == ["first"] and t.is_alive() and waited
        released.set()
    t.join(10)
    assert not errors, errors
    assert inside == ["first", "second"]
    assert not (out / ".lock").exists()
