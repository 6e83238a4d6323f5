"""``conveyorctl scope``: a live page of the conveyor in the browser.

    conveyorctl scope [--ns NS] [--host 127.0.0.1] [--port 8080]

Two threads in one process:

- the ROS thread reads the 1 kHz topics in batches (``client.Tap``), turns them into rows
  (``samples.Assembler``), keeps the last minute at the full rate (``samples.Ring``: the CSV
  download), and about 30 times a second hands the new rows, decimated to one per
  ``DISPLAY_STEP`` of node time, to the web side as one JSON text. It also follows the node's
  /diagnostics, calls its services and re-sends a voltage the page holds (30 Hz, so the node's
  watchdog does not trip).
- the asyncio thread serves the page's files, the CSV and one WebSocket per page (the
  ``websockets`` package). Each page has a short queue of its own: a slow page loses frames,
  one that reads nothing for ``SEND_TIMEOUT`` s or closes is dropped; neither can hold up the
  other pages, the ROS thread or the node (the node publishes best effort to this reader and
  never waits for it). The status counts the pages and the frames slow ones lost.

Safety: a voltage a page holds ends (0 V, sent three times) when that page releases it, closes
or drops, and when the scope stops. If the scope is killed outright, the node's command
watchdog (``command_timeout``) brings it to 0 V.

Loopback (127.0.0.1) by default (see `server`): whoever reaches the page can command the motor.

One module a concern, `run_scope` and the rest importable from here:

- ``bridge``: the ROS thread (`Bridge`: topics, node, status, controls);
- ``stream``: the samples and their way to the pages (`Samples`, `Decimator`, `Client`);
- ``server``: the HTTP server and WebSockets (`Hub`), `run_scope`;
- ``page``: the page's files in ``conveyorctl/static/``.
"""
from .bridge import TICK, ZERO_REPEATS, Bridge
from .page import page_files, read_page_file, static_dir
from .server import DEFAULT_HOST, DEFAULT_PORT, LOOPBACK, Hub, run_scope, url_of
from .stream import (
    CLIENT_QUEUE,
    DISPLAY_STEP,
    HISTORY,
    PAGE_SEND_BUFFER,
    SEND_TIMEOUT,
    SIGNALS,
    WINDOW,
    Client,
    Decimator,
    Samples,
)

__all__ = [
    'run_scope', 'Bridge', 'Hub', 'Client', 'Samples', 'Decimator', 'static_dir', 'page_files',
    'read_page_file', 'url_of', 'DEFAULT_HOST', 'DEFAULT_PORT', 'LOOPBACK', 'WINDOW', 'HISTORY',
    'DISPLAY_STEP', 'TICK', 'ZERO_REPEATS', 'CLIENT_QUEUE', 'PAGE_SEND_BUFFER', 'SEND_TIMEOUT',
    'SIGNALS',
]
