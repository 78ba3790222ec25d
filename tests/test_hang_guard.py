"""The suite's guards against a hung test: a launcher's whole process tree is killed, and a test past the
per-test limit is stopped with every thread's stack printed, instead of holding CI until its own limit."""

import os
import subprocess
import sys
import time
from pathlib import Path

from processes import kill_tree

TESTS = Path(__file__).parent
# a launcher whose child runs in a session of its own and holds the launcher's stdout, as torchrun's ranks do
LAUNCHER = ("import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)'],"
            " start_new_session=True); print('launched', flush=True); time.sleep(600)")


def test_kill_tree_reaches_children_in_their_own_session():
    proc = subprocess.Popen([sys.executable, "-c", LAUNCHER], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "launched"
    t0 = time.monotonic()
    kill_tree(proc.pid)
    out, _ = proc.communicate(timeout=30)  # returns only once the child, which holds the pipe too, is gone
    assert time.monotonic() - t0 < 30 and proc.returncode == -9


def _run_suite_with_limit(tmp_path, body: str, limit_s: float) -> subprocess.CompletedProcess:
    """pytest on one test file, with this suite's conftest and a per-test limit of `limit_s`."""
    (tmp_path / "pytest.ini").write_text("[pytest]\n")  # not the repo's options (-n 2)
    # torch and datasets, which the suite's autouse fixtures use, imported at collection, before the limit runs
    (tmp_path / "test_hangs.py").write_text("import datasets, torch\n" + body)
    env = {**os.environ, "PERACT3D_TEST_LIMIT_S": str(limit_s), "PYTHONPATH": str(TESTS)}
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "conftest", "-p", "no:cacheprovider", "-q",
                           "test_hangs.py"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)


def test_a_test_waiting_on_a_hung_subprocess_fails_at_the_limit(tmp_path):
    body = ("import subprocess, sys\n\ndef test_waits():\n"
            "    r = subprocess.run([sys.executable, '-c', 'import time; time.sleep(600)'])\n"
            "    assert r.returncode == 0, r.returncode\n")
    t0 = time.monotonic()
    r = _run_suite_with_limit(tmp_path, body, 5)
    printed = r.stdout + r.stderr
    assert time.monotonic() - t0 < 120
    assert r.returncode == 1 and "1 failed" in printed, printed[-3000:]
    assert "test_hangs.py::test_waits still running after 5 s" in printed and "test_waits" in printed


def test_a_test_hung_in_process_ends_the_run_with_its_stack(tmp_path):
    body = "import time\n\ndef test_sleeps_in_process():\n    time.sleep(600)\n"
    t0 = time.monotonic()
    r = _run_suite_with_limit(tmp_path, body, 5)
    printed = r.stdout + r.stderr
    assert time.monotonic() - t0 < 120
    assert r.returncode == 1, printed[-3000:]
    assert "still running after 5 s" in printed and "has not returned 5 s after" in printed
    assert 'test_hangs.py", line 5 in test_sleeps_in_process' in printed  # the hung line, from the stack dump
