"""Shared fixtures: one real robosuite cabinet world per test session (building one costs ~2 s)."""

import faulthandler
import os
import shutil
import tempfile
import threading

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def world():
    from lerobot_peract3d.sim.drawer.world import CabinetWorld, draw_episode

    w = CabinetWorld(draw_episode(0))
    yield w
    w.close()


@pytest.fixture(scope="session")
def recorded_dataset(tmp_path_factory):
    """A small real dataset, recorded once per test session by `conversion.record` (2 expert demos)."""
    from conversion import record
    from tiny_configs import RECORDED_REPO, RECORDED_SEEDS

    root = tmp_path_factory.mktemp("recorded") / "open_drawer"
    argv = ["--repo-id", RECORDED_REPO, "--root", str(root), "--episodes", str(len(RECORDED_SEEDS)),
            "--seed", str(RECORDED_SEEDS[0])]
    assert record.main(argv) == 0
    return root


SLOW_FIXTURES = {"recorded_dataset", "recorded"}  # these record real demos (about a minute, once per session)


def pytest_collection_modifyitems(config, items):
    """`-m "not slow"` is the inner loop: no recording, CLI subprocess, learning or DDP test. A test is slow when
    it is marked so or needs a recorded dataset."""
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


TEST_LIMIT_S = float(os.environ.get("PERACT3D_TEST_LIMIT_S", "1200"))  # the slowest test takes ~2 min on 2 cores


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """A test still running after TEST_LIMIT_S (env PERACT3D_TEST_LIMIT_S) is stopped: a hung subprocess would
    otherwise hold the whole run until CI's own limit and say nothing of where it waits."""
    done = threading.Event()
    threading.Thread(target=_stop_overrun, args=(item, done), daemon=True, name="test-watchdog").start()
    try:
        yield
    finally:
        done.set()


def _stop_overrun(item, done: threading.Event) -> None:
    """Past the limit: every thread's stack to the real stderr, the test's subprocesses killed (a test waiting on
    one then fails with its own message), and if the test still has not returned a minute later, the worker
    process exits (pytest-xdist reports the test as crashed and goes on with a new worker)."""
    grace_s = min(60.0, TEST_LIMIT_S)
    if done.wait(TEST_LIMIT_S):
        return
    from processes import kill_tree

    capture = item.config.pluginmanager.getplugin("capturemanager")
    with capture.global_and_fixture_disabled():  # fd 2 is the terminal (or CI's log) again
        os.write(2, f"\n{item.nodeid} still running after {TEST_LIMIT_S:.0f} s: its threads' stacks, then its "
                    f"subprocesses killed\n".encode())
        faulthandler.dump_traceback(2, all_threads=True)
    kill_tree(os.getpid(), dump_python_stacks=True, include_root=False)  # the test's subprocesses, not this one
    if done.wait(grace_s):
        return
    with capture.global_and_fixture_disabled():
        os.write(2, f"{item.nodeid} has not returned {grace_s:.0f} s after its subprocesses were killed: "
                    f"exiting\n".encode())
    os._exit(1)


def pytest_configure(config):
    """Each LeRobotDataset load converts its parquet files to an Arrow copy in HF datasets' cache (up to 0.2 GB
    for a recorded test dataset). Kept in ~/.cache, a full run left ~6 GB there and filled a CI disk. The tests
    keep them in a temporary folder instead: per test (below), and for session fixtures in one removed at exit."""
    session_cache = tempfile.mkdtemp(prefix="peract3d-test-datasets-cache-")
    config.add_cleanup(lambda: shutil.rmtree(session_cache, ignore_errors=True))
    os.environ["HF_DATASETS_CACHE"] = session_cache  # before `datasets` is first imported, which reads it


@pytest.fixture(autouse=True)
def _datasets_cache_in_tmp_path(tmp_path, monkeypatch):
    """A test's Arrow copies go to its tmp_path, which pytest deletes once it passes (tmp_path_retention_policy =
    "failed"); the variable reaches CLI subprocesses too."""
    import datasets

    cache = tmp_path / "hf_datasets_cache"
    monkeypatch.setenv("HF_DATASETS_CACHE", str(cache))
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", cache)


@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread: on a 2-core machine shared with other jobs, 2 OpenMP threads can run 40x slower."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
