"""CPU time of processes from /proc (Linux), as the kernel counts it: never a
process's own report. Used by `dronehold bench daemon` and tools/long_hold.py."""

from __future__ import annotations

import os
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK")


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of one process (all its threads), seconds; None if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK     # fields 14, 15 of stat(5)


def descendants(root: int) -> list[int]:
    """root and every process below it (from the ppid field of /proc/*/stat)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += children.get(pid, [])
    return out


def tree_cpu_s(root: int) -> dict[int, float]:
    """CPU seconds so far of root and every process below it, by pid."""
    return {pid: c for pid in descendants(root) if (c := proc_cpu_s(pid)) is not None}
