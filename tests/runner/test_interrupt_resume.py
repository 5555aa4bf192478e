"""Nothing lost, and the same numbers whatever runs the tasks (real processes, real signals).

- A reference run (``--executor serial``) of a small sweep.
- Ctrl-C: the CLI runs on a local process pool in its own process group; once some tasks are
  persisted, SIGINT goes to the whole group (what a terminal does). ``kill -9``: SIGKILL to the
  CLI process alone, mid-sweep. Either way: exit 130 / killed, no results folder, no ``latest``,
  every file under a final name complete (JSON parses), the finished tasks' files there; then
  ``--resume`` finishes it (Ctrl-C case on the pool, kill -9 case on ``dask-local``), reusing
  the persisted tasks unchanged, and results.json and every table are byte-identical to the
  reference.
- Determinism: a run on an existing Dask cluster (a real ``distributed.LocalCluster`` with two
  worker processes on 127.0.0.1, started here; ``--executor dask://HOST:PORT``) and one on a
  pool of two give byte-identical results.json and tables.
- Worker loss: one Dask worker process SIGKILLed mid-sweep (``dask-local -j 2``: a worker the
  CLI's cluster spawned; ``dask://``: one of a cluster started here), once task files exist and
  tasks remain: the run completes and its results.json and tables are the reference's bytes.
- Scheduler loss: the ``dask://`` cluster closed mid-sweep: exit 3, one line naming the address
  and the partial folder, the finished tasks kept; ``--resume`` (serial) gives the reference.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from run_helpers import cli_command, cli_env, result_files, run_cli, small_experiment_toml

NAME = "sweep"
# 2 systems x 8 distances = 16 wall tasks (~0.1-0.3 s each): enough left to run when the
# interrupt lands after the first few task files (a short sweep can finish in between)
DISTANCES = (0.5, 0.7, 0.9, 1.1, 1.3, 1.5, 1.7, 1.9)  # evenly spaced: a start/stop/step grid


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("resume")
    (d / "sweep.toml").write_text(small_experiment_toml(name=NAME, distances_m=DISTANCES,
                                                        frames=2), encoding="utf-8")
    return d


@pytest.fixture(scope="module")
def reference(work) -> dict[str, bytes]:
    r = run_cli(["run", "sweep.toml", "-o", "ref", "-x", "serial", "-q"], work)
    assert r.returncode == 0, r.stderr
    folder = (work / "ref" / NAME / "latest").resolve()
    files = result_files(folder)
    assert {"results.json", "sweep.csv", "sweep.parquet", "summary.csv"} <= set(files)
    flood = json.loads(files["results.json"])["systems"]["flood"]
    assert len(flood["distance_m"]) == len(DISTANCES)
    return files


def _partials(parent: Path) -> list[Path]:
    return sorted(p for p in parent.iterdir() if p.name.endswith(".partial"))


def _fresh_sigint() -> None:
    """In the child before exec: SIGINT delivered and handled as in a terminal. A child inherits
    its parent's signal mask and ignored signals; after the rest of the suite the pytest process
    may carry a blocked SIGINT (threads of the libraries it loaded), and the run would then never
    see the Ctrl-C this test sends."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start_until_tasks(work: Path, out: str, args: list[str], *,
                       min_tasks: int) -> subprocess.Popen:
    """Start ``tofeval run`` (its own process group) and return once ``min_tasks`` task files
    exist in its partial folder (the caller ends the process)."""
    parent = work / out / NAME
    proc = subprocess.Popen(cli_command("run", "sweep.toml", "-o", out, "-q", *args), cwd=work,
                            env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True, preexec_fn=_fresh_sigint)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            parts = _partials(parent) if parent.is_dir() else []
            done = list((parts[0] / "tasks" / "sweep").glob("*.json")) if parts else []
            if len(done) >= min_tasks:
                return proc
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.02)
        pytest.fail("no task was persisted in time")
    except BaseException:
        _end(proc)
        raise


def _end(proc: subprocess.Popen) -> None:
    """Kill ``proc`` if it still runs, and the workers of its process group it orphaned."""
    if proc.poll() is None:
        proc.kill()
        proc.communicate()
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)


def _start_and_interrupt(work: Path, out: str, args: list[str], *, min_tasks: int,
                         sig: int, group: bool) -> tuple[int, Path]:
    """Start ``tofeval run``, wait until ``min_tasks`` task files exist, send ``sig``."""
    parent = work / out / NAME
    proc = _start_until_tasks(work, out, args, min_tasks=min_tasks)
    try:
        if group:
            os.killpg(proc.pid, sig)
        else:
            os.kill(proc.pid, sig)
        _, err = proc.communicate(timeout=120)
        rc = proc.returncode
    finally:
        _end(proc)  # and the workers orphaned by kill -9 (they are ours, in the run's group)
    assert "Traceback" not in err.decode(), err.decode()
    parts = _partials(parent)
    assert len(parts) == 1, sorted(os.listdir(parent))
    return rc, parts[0]


def _check_tree_after_interrupt(parent: Path, partial: Path) -> dict[str, tuple[int, bytes]]:
    """No results folder, no latest, every finally-named file whole; returns the task files."""
    # the run's lock file stays after a kill -9 (unlocked: the next run takes and removes it)
    assert sorted(set(os.listdir(parent)) - {".lock"}) == [partial.name], os.listdir(parent)
    assert not (parent / "latest").exists()
    assert partial.name.startswith(".")  # hidden: never taken for a results folder
    tasks = {}
    for p in partial.rglob("*"):
        if not p.is_file() or p.name.startswith("."):
            continue  # .lock, hidden temporaries (a kill -9 may leave one; resume removes it)
        if p.suffix == ".json":
            json.loads(p.read_text(encoding="utf-8"))  # whole, never half-written
        if p.parent.name == "sweep":
            tasks[p.name] = (p.stat().st_mtime_ns, p.read_bytes())
    assert (partial / "config.resolved.toml").is_file() and (partial / "versions.json").is_file()
    return tasks


def _resume_and_compare(work: Path, out: str, args: list[str], tasks_before, reference,
                        partial_name: str) -> None:
    r = run_cli(["run", "sweep.toml", "-o", out, "-q", "--resume", *args], work)
    assert r.returncode == 0, r.stderr
    assert f"resumed {partial_name}: {len(tasks_before)} finished task(s) reused" in r.stderr, \
        r.stderr
    parent = work / out / NAME
    final = (parent / "latest").resolve()
    assert final.name == partial_name[1:].split(".")[0]  # named after the interrupted start
    assert sorted(os.listdir(parent)) == sorted([final.name, "latest"])
    assert not [p for p in parent.rglob("*") if p.name.startswith(".")]  # no temp, no lock
    for name, (mtime, data) in tasks_before.items():  # reused, not recomputed or rewritten
        p = final / "tasks" / "sweep" / name
        assert p.stat().st_mtime_ns == mtime and p.read_bytes() == data
    assert len(list((final / "tasks" / "sweep").glob("*.json"))) == 2 * len(DISTANCES)
    got = result_files(final)
    assert set(got) == set(reference)
    for name in reference:
        assert got[name] == reference[name], name


def test_ctrl_c_then_resume_gives_the_uninterrupted_results(work, reference):
    rc, partial = _start_and_interrupt(work, "ctrlc", ["-x", "local", "-j", "2"], min_tasks=3,
                                       sig=signal.SIGINT, group=True)
    assert rc == 130
    parent = work / "ctrlc" / NAME
    tasks = _check_tree_after_interrupt(parent, partial)
    assert 3 <= len(tasks) < 2 * len(DISTANCES)
    assert not list(partial.rglob("*.tmp"))  # an orderly stop removes its temporaries
    _resume_and_compare(work, "ctrlc", ["-x", "local", "-j", "2"], tasks, reference,
                        partial.name)


def test_kill_9_then_resume_on_dask_gives_the_uninterrupted_results(work, reference):
    rc, partial = _start_and_interrupt(work, "kill9", ["-x", "serial"], min_tasks=2,
                                       sig=signal.SIGKILL, group=False)
    assert rc == -signal.SIGKILL
    parent = work / "kill9" / NAME
    tasks = _check_tree_after_interrupt(parent, partial)
    assert 2 <= len(tasks) < 2 * len(DISTANCES)
    _resume_and_compare(work, "kill9", ["-x", "dask-local", "-j", "2"], tasks, reference,
                        partial.name)


def test_resume_without_an_interrupted_run_starts_afresh_and_never_overwrites(work, reference):
    before = {p: p.read_bytes() for p in (work / "ref").rglob("*") if p.is_file()}
    r = run_cli(["run", "sweep.toml", "-o", "ref", "-q", "--resume", "-j", "2"], work)
    assert r.returncode == 0, r.stderr
    assert "nothing to resume" in r.stderr
    folders = sorted(p for p in (work / "ref" / NAME).iterdir() if not p.is_symlink())
    assert len(folders) == 2  # a new folder beside the first, which is untouched
    assert {p: p.read_bytes() for p in before} == before
    assert result_files((work / "ref" / NAME / "latest").resolve()) == reference


def test_existing_dask_cluster_gives_the_same_bytes(work, reference):
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=":0") as cluster:
        port = cluster.scheduler_address.rsplit(":", 1)[1]
        r = run_cli(["run", "sweep.toml", "-o", "dask", "-q", "-x", f"dask://127.0.0.1:{port}"],
                    work)
        assert r.returncode == 0, r.stderr
        assert len(cluster.scheduler_info["workers"]) == 2
    got = result_files((work / "dask" / NAME / "latest").resolve())
    assert got == reference


def _spawned_workers(pid: int) -> list[int]:
    """The worker processes of the LocalCluster that process ``pid`` runs (its nannies, in that
    process, spawn them: ``multiprocessing.spawn``), by pid."""
    import psutil

    found = []
    for child in psutil.Process(pid).children(recursive=True):
        with contextlib.suppress(psutil.Error):
            if "spawn_main" in " ".join(child.cmdline()):
                found.append(child.pid)
    return sorted(found)


def _kill_a_worker_and_finish(proc: subprocess.Popen, parent: Path, worker_pid: int) -> str:
    """SIGKILL ``worker_pid`` while tasks of the sweep remain; the run's stderr once it ends."""
    try:
        (partial,) = _partials(parent)
        left = 2 * len(DISTANCES) - len(list((partial / "tasks" / "sweep").glob("*.json")))
        os.kill(worker_pid, signal.SIGKILL)
        assert left >= 4, left  # tasks were left for the lost worker's share (kill mid-sweep)
        _, err = proc.communicate(timeout=240)
    finally:
        _end(proc)
    return err.decode()


def _check_complete(parent: Path, reference: dict[str, bytes]) -> None:
    final = (parent / "latest").resolve()
    assert len(list((final / "tasks" / "sweep").glob("*.json"))) == 2 * len(DISTANCES)
    assert result_files(final) == reference
    assert not [p for p in parent.rglob("*") if p.name.startswith(".")]  # no partial, no lock


def test_worker_killed_mid_sweep_on_dask_local_gives_the_same_bytes(work, reference):
    proc = _start_until_tasks(work, "wlocal", ["-x", "dask-local", "-j", "2"], min_tasks=2)
    workers = _spawned_workers(proc.pid)
    assert len(workers) == 2, workers
    err = _kill_a_worker_and_finish(proc, work / "wlocal" / NAME, workers[0])
    assert proc.returncode == 0, err  # its nanny started another; Dask ran the lost tasks again
    assert "Traceback" not in err, err
    _check_complete(work / "wlocal" / NAME, reference)


@pytest.fixture(scope="module")
def cluster():
    """A scheduler and two nanny-kept worker processes on 127.0.0.1 for the two tests below
    (one cluster: its workers import the libraries once); the second closes it."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=":0") as c:
        yield c


def test_worker_killed_mid_sweep_on_a_dask_scheduler_gives_the_same_bytes(work, reference,
                                                                           cluster):
    from distributed import Client

    with Client(cluster) as client:
        port = cluster.scheduler_address.rsplit(":", 1)[1]
        workers = sorted(client.run(os.getpid).values())
        proc = _start_until_tasks(work, "wremote", ["-x", f"dask://127.0.0.1:{port}"],
                                  min_tasks=2)
        err = _kill_a_worker_and_finish(proc, work / "wremote" / NAME, workers[0])
        assert proc.returncode == 0, err
        assert "Traceback" not in err, err
        client.wait_for_workers(2, timeout=60)  # the nanny's replacement
        assert workers[0] not in client.run(os.getpid).values()
    _check_complete(work / "wremote" / NAME, reference)


def test_scheduler_gone_mid_sweep_keeps_the_tasks_and_resume_finishes(work, reference, cluster):
    """Exit 3 (the CLI's "ran but could not finish"; 2 is bad input), one line naming the
    scheduler as given, the finished tasks in the partial folder; a serial --resume ends it."""
    address = f"dask://127.0.0.1:{cluster.scheduler_address.rsplit(':', 1)[1]}"
    proc = _start_until_tasks(work, "gone", ["-x", address], min_tasks=2)
    try:
        cluster.close()  # the scheduler and its workers go away mid-sweep
        _, err = proc.communicate(timeout=120)
    finally:
        _end(proc)
    err = err.decode()
    assert proc.returncode == 3, err
    assert err.strip().count("\n") == 0 and "Traceback" not in err, err
    assert f"Dask scheduler at {address}" in err and "--resume" in err, err
    parent = work / "gone" / NAME
    (partial,) = _partials(parent)
    assert partial.name in err
    tasks = _check_tree_after_interrupt(parent, partial)
    assert 2 <= len(tasks) < 2 * len(DISTANCES)
    _resume_and_compare(work, "gone", ["-x", "serial"], tasks, reference, partial.name)


def test_bad_executor_specs_are_one_line_errors(work):
    for spec, text in [("cloud", "'cloud' is not one of"),
                       ("dask://127.0.0.1", "is not dask://HOST:PORT")]:
        r = run_cli(["run", "sweep.toml", "-o", "bad", "-x", spec], work)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.strip().count("\n") == 0 and "--executor" in r.stderr, r.stderr
        assert text in r.stderr, r.stderr
