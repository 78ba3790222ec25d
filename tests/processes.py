"""Ending a test's subprocesses for good: a launcher's children can outlive it in sessions of their own."""

import os
import signal
import time

import psutil


def process_tree(pid: int) -> list[psutil.Process]:
    """`pid` and all its descendants now (a descendant whose parent dies is re-parented and no longer found)."""
    try:
        root = psutil.Process(pid)
        return [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def kill_tree(pid: int, dump_python_stacks: bool = False, include_root: bool = True) -> None:
    """SIGKILL every descendant of `pid`, and `pid` itself if `include_root`. torchrun starts each rank with
    `start_new_session=True`, so killing the launcher's process group leaves the ranks running, holding the pipes
    the test reads. With `dump_python_stacks`, each process is first sent SIGABRT, which a Python started with
    PYTHONFAULTHANDLER=1 answers by printing every thread's stack to its stderr: where a hung run waits."""
    procs = process_tree(pid)[0 if include_root else 1:]
    # this process's own children are left for their Popen to reap, so that its returncode says they were killed
    others = [p for p in procs if _parent(p) != os.getpid()]
    if dump_python_stacks:
        for p in procs:
            try:
                p.send_signal(signal.SIGABRT)
            except psutil.NoSuchProcess:
                pass
        time.sleep(2.0)
    for p in procs:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(others, timeout=30)


def _parent(p: psutil.Process) -> int | None:
    try:
        return p.ppid()
    except psutil.NoSuchProcess:
        return None
