"""Real-time scheduling for the threads that stand for hardware or supervise it (no ROS, no CAN).

Linux only; elsewhere, or without the privilege (CAP_SYS_NICE, RLIMIT_RTPRIO), the thread runs
on at normal scheduling and the caller is told why.
"""
from __future__ import annotations

import os


def set_fifo(priority: int, thread: int = 0) -> str:
    """SCHED_FIFO ``priority`` for ``thread`` (a native thread id; 0: the calling thread, and
    every thread it starts from then on inherits it). 0: normal scheduling. Returns '' when
    granted, else the reason it was not (one line)."""
    try:
        if priority:
            os.sched_setscheduler(thread, os.SCHED_FIFO, os.sched_param(int(priority)))
        else:
            os.sched_setscheduler(thread, os.SCHED_OTHER, os.sched_param(0))
    except AttributeError:
        return 'this platform has no sched_setscheduler'
    except OSError as error:
        return error.strerror or str(error)
    return ''
