"""Small tasks for the executor tests (importable by name in worker processes and Ray workers)."""

import os
import signal
import time
from pathlib import Path


def square(x):
    return x * x


def fail(x):
    raise ValueError(f"task {x} failed on purpose")


def kill_self_once(task):
    """SIGKILL this worker process on the first attempt (marked by a file), return ``value`` after."""
    marker, value = task
    marker = Path(marker)
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return value


def kill_self(task):
    os.kill(os.getpid(), signal.SIGKILL)


def wait_to_be_killed(task):
    """Write this process's id to ``marker`` and sleep (the test kills the process from
    outside); on a later attempt, where the marker exists, return ``value`` at once."""
    marker, value = task
    marker = Path(marker)
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        time.sleep(60)
    return value


def node_of(seconds):
    """The Ray node this task ran on, after ``seconds`` of sleep (to make tasks overlap)."""
    import ray

    time.sleep(seconds)
    return ray.get_runtime_context().get_node_id()
