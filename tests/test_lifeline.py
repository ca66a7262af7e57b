"""Children end with the process that started them (runtime.lifeline): a demo
launcher killed with SIGKILL leaves no daemon, stage or simulator behind."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


ROOT = Path(__file__).resolve().parents[1]
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _descendants(pid: int) -> set[int]:
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = (task / "children").read_text().split()
            except OSError:
                continue
            for k in map(int, kids):
                if k not in out:
                    out.add(k)
                    todo.append(k)
    return out


def _wait_gone(pids: set[int], timeout_s: float) -> set[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        left = {p for p in pids if _alive(p)}
        if not left:
            return left
        time.sleep(0.1)
    return {p for p in pids if _alive(p)}


@linux_only
def test_child_gets_sigterm_when_parent_is_killed(tmp_path):
    # parent: starts a child that arms the lifeline and sleeps; then the parent is SIGKILLed
    child_code = textwrap.dedent("""
        import os, sys, time
        from dronehold.runtime.lifeline import die_with_parent
        assert die_with_parent(int(sys.argv[1]))
        open(sys.argv[2], "w").write(str(os.getpid()))
        time.sleep(60)
    """)
    parent_code = textwrap.dedent(f"""
        import os, subprocess, sys, time
        subprocess.Popen([sys.executable, "-c", {child_code!r}, str(os.getpid()), sys.argv[1]])
        time.sleep(60)
    """)
    marker = tmp_path / "child.pid"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    parent = subprocess.Popen([sys.executable, "-c", parent_code, str(marker)], env=env)
    try:
        deadline = time.monotonic() + 30
        while not marker.exists() or not marker.read_text():
            assert time.monotonic() < deadline, "child did not start"
            time.sleep(0.05)
        child = int(marker.read_text())
        assert _alive(child)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        assert not _wait_gone({child}, 5.0), "child outlived its killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()


@linux_only
def test_parent_already_gone_signals_at_once():
    # a parent pid that is not ours: the call raises the signal in this process at once
    code = "import signal, sys; from dronehold.runtime.lifeline import die_with_parent; " \
           "signal.signal(signal.SIGTERM, lambda *_: sys.exit(42)); die_with_parent(1); sys.exit(0)"
    r = subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=30)
    assert r.returncode == 42


@linux_only
@pytest.mark.slow
def test_demo_launcher_killed_leaves_nothing(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RUNTIME_DIRECTORY": str(tmp_path)}
    demo = subprocess.Popen([sys.executable, "-m", "dronehold", "demo", "--headless", "--seconds", "120"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    tree: set[int] = set()
    try:
        # up when the status lines come: sim, daemon and its seven stages exist by then
        deadline = time.monotonic() + 150
        for line in demo.stdout:
            if " battery " in line:         # the first status line
                break
            assert time.monotonic() < deadline, "demo did not come up"
        tree = _descendants(demo.pid)
        assert len(tree) >= 3, f"expected sim, daemon and stages under the launcher, got {tree}"
        demo.send_signal(signal.SIGKILL)
        demo.wait(10)
        left = _wait_gone(tree, 5.0)
        assert not left, f"processes left after the launcher was killed: {sorted(left)}"
    finally:
        if demo.poll() is None:
            demo.kill()
        for p in tree | _descendants(os.getpid()):     # never leave a failing run's orphans flying
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
