"""The stream of samples from the ROS thread to the pages.

`Samples` keeps what the ROS thread takes from the topics: the last ``HISTORY`` s at the full
rate (the CSV download) and the rows not yet sent, which go to the pages decimated to one per
``DISPLAY_STEP`` of node time, as one JSON text a frame. `Client` is one page's end: a short
queue that drops its oldest frame for a slow page, and the sender that drops a page which reads
nothing for ``SEND_TIMEOUT`` s, so no page can hold up another, the ROS thread or the node.
"""
from __future__ import annotations

import asyncio
import json
import math
import threading
import typing

import numpy as np

from ..samples import COL, Assembler, Ring

if typing.TYPE_CHECKING:
    from .server import Hub

WINDOW = 10.0  # s shown
HISTORY = 60.0  # s kept at the full rate (CSV download)
DISPLAY_STEP = 0.005  # s of node time per point sent to a page (200 points/s)
CLIENT_QUEUE = 8  # frames waiting for one page before its oldest are dropped
# bytes the kernel may hold unsent for one page (Linux doubles it): a page that stops reading
# backs up within seconds, and then loses frames, instead of a send buffer grown to megabytes
# (Linux's autotuning) taking minutes of frames that would reach it ever later
PAGE_SEND_BUFFER = 16 * 1024
SEND_TIMEOUT = 10.0  # s a send may wait on a page before the scope drops that page
SIGNALS = ('x_m', 'setpoint', 'theta', 'voltage_cmd', 'voltage_applied', 'current')


def _json_list(values, digits: int) -> list:
    return [None if v != v else round(v, digits) for v in values.tolist()]


class Decimator:
    """One row per ``step`` of node time (the first row in each step), for display only."""

    def __init__(self, step: float):
        self.step = step
        self.bucket = -math.inf

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        if not len(rows):
            return rows
        buckets = np.floor(rows[:, 0] / self.step)
        keep = np.empty(len(rows), dtype=bool)
        keep[0] = buckets[0] != self.bucket
        keep[1:] = buckets[1:] != buckets[:-1]
        self.bucket = buckets[-1]
        return rows[keep]

    def reset(self) -> None:
        self.bucket = -math.inf


class Samples:
    """The rows taken from the node's topics (in the ROS thread), kept and sent to the pages
    through ``post`` (`Hub.post`: a text to every page, from any thread)."""

    def __init__(self, post: typing.Callable[[str], None]):
        self.post = post
        self.lock = threading.Lock()  # guards ring, assembler origin, torque constant
        self.ring = Ring(int(HISTORY * 2000) + 1)  # a minute at up to 2 kHz
        self.assembler = Assembler()
        self.decimator = Decimator(DISPLAY_STEP)
        self.torque_constant = None
        self.received = 0
        self._pending = []  # rows not yet sent to the pages

    def take(self, tap) -> None:
        """The rows of the batches ``tap`` (a raw ``client.Tap``) holds now."""
        applied = tap.take('voltage_applied')
        joints = tap.take('joint_states')
        applied += tap.take('voltage_applied')  # published before the states just taken
        rows = self.assembler.feed_raw(joints, applied, tap.take('voltage_cmd'),
                                       tap.take('load_position_setpoint'))
        if not len(rows):
            return
        self.received += len(rows)
        restarted = np.nonzero(np.diff(rows[:, 0]) < 0)[0]
        with self.lock:
            if restarted.size or self.assembler.restarts:
                # the node started again: its time runs from 0 again, so does the view
                self.assembler.restarts = 0
                self.ring.clear()
                self.decimator.reset()
                self._pending.clear()
                if restarted.size:
                    rows = rows[restarted[-1] + 1:]
                self.post(json.dumps({'type': 'restart'}))
            self.ring.extend(rows)
        self._pending.append(rows)

    def send(self) -> None:
        """The rows taken since the last frame, decimated, as one frame to every page."""
        if not self._pending:
            return
        rows = self.decimator(np.concatenate(self._pending))
        self._pending = []
        if len(rows):
            self.post(self.frame(rows))

    def frame(self, rows: np.ndarray) -> str:
        """Rows as the page's data message: time and one list per signal (null for NaN)."""
        effort = rows[:, COL['effort']]
        current = effort / self.torque_constant if self.torque_constant else effort
        columns = {'t': _json_list(rows[:, COL['time']], 4)}
        for name in SIGNALS:
            values = current if name == 'current' else rows[:, COL[name]]
            columns[name] = _json_list(values, 6)
        return json.dumps({'type': 'data', **columns}, separators=(',', ':'))

    def history(self) -> str | None:
        """The last WINDOW seconds, decimated, for a page that just connected."""
        with self.lock:
            rows = self.ring.last(WINDOW)
        if not len(rows):
            return None
        return self.frame(Decimator(DISPLAY_STEP)(rows))

    def last(self, seconds: float) -> tuple[np.ndarray, int, float | None]:
        """The last ``seconds`` at the full rate, with the node time's origin [ns] and the
        torque constant (what a CSV of them needs)."""
        with self.lock:
            return self.ring.last(seconds), self.assembler.origin_ns or 0, self.torque_constant


class Client:
    """One page: its queue of frames and a way back for answers (thread-safe)."""

    _ids = iter(range(1, 1 << 62))

    def __init__(self, hub: Hub, connection):
        self.id = next(self._ids)
        self.hub = hub
        self.connection = connection
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=CLIENT_QUEUE)
        self.dropped = 0

    def push(self, text: str) -> None:  # in the event loop
        if self.queue.full():
            self.queue.get_nowait()  # a slow page loses its oldest frame, nobody waits
            self.dropped += 1
            self.hub.dropped += 1
        self.queue.put_nowait(text)

    def answer(self, name: str, success: bool, message: str) -> None:  # from any thread
        self.hub.post(json.dumps({'type': 'answer', 'name': name, 'success': success,
                                  'message': message}), only=self)

    async def pump(self, hello: typing.Callable[[], dict],
                   history: typing.Callable[[], str | None]) -> None:
        """To this page: hello, the last window, then its queue. A send that waits
        SEND_TIMEOUT on a page that reads nothing ends the page (websockets' ping timeout
        cannot: its ping waits behind the frames), so the handler cleans up and a voltage it
        held ends."""
        connection = self.connection
        try:
            await asyncio.wait_for(connection.send(json.dumps(
                {**hello(), 'you': self.id})), SEND_TIMEOUT)
            frames = await asyncio.to_thread(history)
            if frames is not None:
                await asyncio.wait_for(connection.send(frames), SEND_TIMEOUT)
            while True:
                text = await self.queue.get()
                await asyncio.wait_for(connection.send(text), SEND_TIMEOUT)
        except asyncio.TimeoutError:
            connection.transport.abort()  # the handler's loop ends: it cleans up
        except Exception:  # noqa: BLE001 - closed: the handler cleans up
            pass
