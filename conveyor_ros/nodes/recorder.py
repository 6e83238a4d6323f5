"""Lossless recording of every control period to MCAP (``record_file``), off the control loop.

The loop only appends a tuple to a bounded queue (no I/O, no encoding, no lock it could wait
on); a writer thread drains the queue into ``twin.record_format.RecordWriter`` (rosbag2's
layout: ros2msg schemas, CDR). A full queue drops the record and counts it, so a slow disk can
never hold the loop up: diagnostics show the count, and it must stay 0.

Files are written unbuffered chunk by chunk, so after a kill -9 a file is readable up to its last
written chunk; a clean stop (SIGINT, SIGTERM, deactivate, a new ``record_file``) writes the
summary and index. Each continuous run gets its own file: ``~/reset`` or a new start of the loop
closes the current file and continues in ``NAME-1.mcap``, ``NAME-2.mcap``, ...
"""
from __future__ import annotations

import collections
import os
import threading

from ..twin.record_format import RecordWriter

#: records the queue holds before it drops (a minute at 1 kHz, three records a period at most)
QUEUE_LIMIT = 180_000
DRAIN_INTERVAL = 0.02  # s between the writer thread's looks at the queue
CHUNK_SIZE = 128 * 1024  # bytes: about a second of 1 kHz states per chunk (what a kill -9 loses)


def numbered(path: str, index: int) -> str:
    """``run.mcap``, ``run-1.mcap``, ``run-2.mcap``, ..."""
    if index == 0:
        return path
    stem, ext = os.path.splitext(path)
    return f'{stem}-{index}{ext or ".mcap"}'


class LoopRecorder:
    """One record file at a time, fed from the control loop, written by its own thread."""

    def __init__(self, path: str, metadata: dict, namespace: str = '', logger=None,
                 name: str = ''):
        self.path = path
        self.name = name or path  # the record_file it records for (path may be numbered)
        self.metadata = metadata
        self.namespace = namespace
        self.logger = logger
        self.dropped = 0
        self.periods = 0  # written
        self.files: list[str] = []
        self._queue: collections.deque = collections.deque()
        self._stop = threading.Event()
        self._writer: RecordWriter | None = None
        self._stream = None
        self._error = ''
        self._open(path)
        self._thread = threading.Thread(target=self._drain_loop, name='conveyor-recorder',
                                        daemon=True)
        self._thread.start()

    # --- the loop's side: append only -------------------------------------------------------
    def _put(self, record: tuple) -> None:
        if len(self._queue) >= QUEUE_LIMIT or self._error:
            self.dropped += 1
            return
        self._queue.append(record)

    def period(self, stamp_ns: int, applied: float, theta: float, omega: float,
               motor_effort: float, x_m: float, v_m: float, log_ns: int) -> None:
        self._put(('period', stamp_ns, applied, theta, omega, motor_effort, x_m, v_m, log_ns))

    def command(self, arrival_ns: int, voltage: float) -> None:
        self._put(('command', arrival_ns, voltage))

    def diagnostics(self, stamp_ns: int, status: dict) -> None:
        self._put(('diagnostics', stamp_ns, status))

    def next_file(self) -> None:
        """Close the current file (valid) and go on in the next numbered one."""
        self._put(('next',))

    # --- the writer thread ------------------------------------------------------------------
    def _open(self, path: str) -> None:
        directory = os.path.dirname(os.path.abspath(path))
        os.makedirs(directory, exist_ok=True)
        # unbuffered: every chunk reaches the file when the writer finishes it
        self._stream = open(path, 'wb', buffering=0)
        self._writer = RecordWriter(self._stream, self.metadata, self.namespace,
                                    chunk_size=CHUNK_SIZE)
        self.files.append(path)

    def _close_file(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def _write(self, record: tuple) -> None:
        kind = record[0]
        if kind == 'period':
            *values, log_ns = record[1:]
            self._writer.write_period(*values, log_ns=log_ns)
            self.periods += 1
        elif kind == 'command':
            self._writer.write_command(*record[1:])
        elif kind == 'diagnostics':
            self._writer.write_diagnostics(record[1], [record[2]])
        elif kind == 'next':
            self._close_file()
            self._open(numbered(self.path, len(self.files)))

    def _drain(self) -> None:
        queue = self._queue
        while queue:
            record = queue.popleft()
            try:
                self._write(record)
            except (OSError, ValueError) as error:  # a full disk, a closed file: stop writing
                self._error = str(error)
                queue.clear()
                if self.logger is not None:
                    self.logger.error(f'recording to {self.files[-1]} stopped: {error}')
                return

    def _drain_loop(self) -> None:
        while not self._stop.is_set():
            self._drain()
            self._stop.wait(DRAIN_INTERVAL)
        self._drain()

    def close(self) -> None:
        """Write what is queued, then the summary and index. Idempotent."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=30.0)
        try:
            self._close_file()
        except (OSError, ValueError) as error:
            self._error = self._error or str(error)

    def status(self) -> dict:
        return {'record_file': self.files[-1] if self.files else '',
                'record_periods': self.periods, 'record_dropped': self.dropped,
                'record_queue': len(self._queue), **({'record_error': self._error}
                                                     if self._error else {})}
