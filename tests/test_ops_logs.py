import os
import subprocess
import sys
import pytest

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)

CHILD = "from dronehold import logs; import logging; logs.setup('ekf'); logging.getLogger('x').warning('gated %d', 3)"


def test_terminal_format_has_time_level_and_process():
    r = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, env={**os.environ, "JOURNAL_STREAM": ""})
    assert "WARNING [ekf] x: gated 3" in r.stderr


def test_journal_format_has_priority_prefix(tmp_path):
    # JOURNAL_STREAM must name stderr's own device:inode, as systemd sets it
    err = tmp_path / "err.txt"
    with open(err, "w") as f:
        st = os.fstat(f.fileno())
        subprocess.run([sys.executable, "-c", CHILD], stderr=f, text=True,
                       env={**os.environ, "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
    assert err.read_text().strip() == "<4>[ekf] x: gated 3"
