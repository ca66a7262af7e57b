"""Child processes that end with the process that started them.

A launcher killed with SIGKILL cannot clean up: without this its daemon, the
daemon's stage processes and the simulator run on as orphans, still commanding
a drone nobody watches. Linux's PR_SET_PDEATHSIG makes the kernel send the
child a signal when its parent dies; SIGTERM lets the child stop the way it
always does (a daemon lands first). Under systemd the daemon's parent is the
service manager, which does not die, so a supervised daemon is not affected.

The signal is tied to the parent *thread* that forked the child, so callers
start children from a thread that lives as long as the parent (the main one).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel for `sig` when the parent goes; True when it is armed.

    Call it in the child. If the parent `parent_pid` is already gone (it died
    between the fork and this call), the signal is raised now."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), sig)
    return True


def preexec_die_with(parent_pid: int, sig: int = signal.SIGTERM):
    """A `subprocess.Popen(preexec_fn=...)` that arms `die_with_parent` in the child."""
    return lambda: die_with_parent(parent_pid, sig)
