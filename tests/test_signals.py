"""StopFlag: set by SIGINT and SIGTERM in any order and number, read by a loop; it holds no
lock a second signal could wait on (threading.Event.set does: a handler interrupted by
another signal on the same thread then deadlocks)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from actnet.signals import StopFlag

CHILD = """
from actnet.signals import StopFlag
flag = StopFlag().install()
print("ready", flush=True)
while not flag.wait(0.2):
    pass
"""


def test_a_burst_of_mixed_signals_stops_the_loop():
    proc = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline() == "ready\n"
    for i in range(200):
        os.kill(proc.pid, signal.SIGINT if i % 2 else signal.SIGTERM)
    assert proc.wait(timeout=10) == 0


def test_wait_sleeps_until_the_flag_is_set_or_the_time_is_up():
    import threading

    idle = StopFlag()
    t0 = time.monotonic()
    assert idle.wait(0.05) is False and time.monotonic() - t0 >= 0.05
    flag = StopFlag()
    threading.Timer(0.1, flag.set).start()
    t0 = time.monotonic()
    assert flag.wait(30.0) is True and time.monotonic() - t0 < 10.0
