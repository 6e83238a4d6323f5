"""The scope's web side, in its asyncio thread: one HTTP server (the ``websockets`` package) for
the page's files, the CSV download and one WebSocket per page; and `run_scope`, which starts it
and the ROS thread (`bridge.Bridge`).

Loopback (127.0.0.1) by default: whoever reaches the page can command the motor. The WebSocket
accepts only pages served from this scope (Origin must match Host), and on loopback only the
loopback host names, so another web site open in the same browser cannot command it.
"""
from __future__ import annotations

import asyncio
import json
import socket

from ..client import CtlError
from .bridge import Bridge
from .page import page_files, read_page_file
from .stream import PAGE_SEND_BUFFER, Client

DEFAULT_HOST, DEFAULT_PORT = '127.0.0.1', 8080
LOOPBACK = ('127.0.0.1', 'localhost', '::1', '[::1]')


class Hub:
    """The asyncio side: pages, their queues, the HTTP routes."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.url = url_of(host, port)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.clients: set[Client] = set()
        self.dropped = 0  # frames slow pages lost, all pages since the start
        self.bridge: Bridge | None = None
        self.files = page_files()

    def post(self, text: str, only: Client | None = None) -> None:
        """From any thread: a text to every page (or one)."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._deliver, text, only)
        except RuntimeError:  # the loop is closing
            pass

    def _deliver(self, text: str, only: Client | None) -> None:
        for client in ([only] if only is not None else list(self.clients)):
            if client in self.clients:
                client.push(text)

    # ------------------------------------------------------------------ HTTP
    def _allowed_host(self, request) -> bool:
        host = request.headers.get('Host', '')
        if self.host not in LOOPBACK:
            return True  # served to the network on purpose
        name = host.rsplit(':', 1)[0] if not host.startswith('[') else host.split(']')[0] + ']'
        return name in LOOPBACK

    async def process_request(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        def respond(status: int, reason: str, body: bytes, content_type: str,
                    extra: dict | None = None):
            headers = Headers({'Content-Type': content_type, 'Content-Length': str(len(body)),
                               'Cache-Control': 'no-store', 'Connection': 'close',
                               'X-Content-Type-Options': 'nosniff', **(extra or {})})
            return Response(status, reason, headers, body)
        if not self._allowed_host(request):
            return respond(403, 'Forbidden', b'wrong Host for a loopback server\n',
                           'text/plain; charset=utf-8')
        path = request.path.split('?', 1)[0]
        if path == '/ws':
            origin = request.headers.get('Origin')
            if origin is not None and origin != 'http://' + request.headers.get('Host', ''):
                return respond(403, 'Forbidden', b'this WebSocket serves its own page only\n',
                               'text/plain; charset=utf-8')
            return None  # the WebSocket handshake goes on
        if path == '/download.csv':
            name, text = await asyncio.to_thread(self.bridge.csv)
            return respond(200, 'OK', text.encode(), 'text/csv; charset=utf-8',
                           {'Content-Disposition': f'attachment; filename="{name}"'})
        file = self.files.get(path)
        if file is None:
            return respond(404, 'Not Found', b'not found\n', 'text/plain; charset=utf-8')
        body, kind = read_page_file(file)
        return respond(200, 'OK', body, kind)

    # ------------------------------------------------------------------ WebSocket
    async def handler(self, connection) -> None:
        sock = connection.transport.get_extra_info('socket')
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, PAGE_SEND_BUFFER)
        client = Client(self, connection)
        self.clients.add(client)
        sender = asyncio.create_task(client.pump(self.bridge.hello,
                                                 self.bridge.samples.history))
        try:
            async for text in connection:
                try:
                    message = json.loads(text)
                    if not isinstance(message, dict):
                        raise ValueError
                except ValueError:
                    client.answer('?', False, 'not a JSON object')
                    continue
                self.bridge.control(client, message)
        except Exception:  # noqa: BLE001 - a page that went away in any manner
            pass
        finally:
            self.clients.discard(client)
            sender.cancel()
            self.bridge.control(client, {'type': 'closed'})

    async def serve(self, ready: asyncio.Event | None = None, stop: asyncio.Event | None = None):
        from websockets.asyncio.server import serve
        self.loop = asyncio.get_running_loop()
        async with serve(self.handler, self.host, self.port, process_request=self.process_request,
                         compression=None, ping_interval=5, ping_timeout=10, max_size=2**16,
                         close_timeout=1,
                         server_header='conveyorctl-scope') as server:
            sockets = server.sockets
            if sockets:
                self.port = sockets[0].getsockname()[1]
            self.url = url_of(self.host, self.port)
            if ready is not None:
                ready.set()
            await (stop.wait() if stop is not None else asyncio.Future())


def url_of(host: str, port: int) -> str:
    shown = f'[{host}]' if ':' in host else host
    return f'http://{shown}:{port}/'


def run_scope(ns: str, host: str, port: int, node_name: str | None = None,
              say=print) -> int:
    hub = Hub(host, port)
    bridge = Bridge(ns, node_name, hub, say)
    hub.bridge = bridge

    async def main():
        ready = asyncio.Event()
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        import signal
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        task = asyncio.create_task(hub.serve(ready, stop))
        done, _ = await asyncio.wait([task, asyncio.create_task(ready.wait())],
                                     return_when=asyncio.FIRST_COMPLETED)
        if task in done:
            task.result()  # raises: e.g. the port is taken
        where = ('loopback only: this machine alone can open it' if host in LOOPBACK else
                 f'on {host}: ANY machine that reaches it can command the motor')
        say(f'scope: {url_of(host, hub.port)} ({where}; --host/--port to change) for the '
            f'conveyor in {bridge.ns}; Ctrl-C stops it', flush=True)
        # only now: the URL is the first line, whatever the bridge finds and says first
        await asyncio.to_thread(bridge.start)
        await task

    try:
        asyncio.run(main())
    except OSError as error:
        raise CtlError(f'cannot serve on {host}:{port}: {error.strerror or error}') from None
    finally:
        bridge.stop()
    return 0
