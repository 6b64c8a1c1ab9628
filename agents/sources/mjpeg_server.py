"""The sim's rendered views as IP cameras: one HTTP MJPEG stream per camera, on loopback.

`GET /<camera>.mjpg` answers `multipart/x-mixed-replace` and sends each rendered frame once, as
it is rendered (a camera that renders nothing sends nothing, as a stopped stream does);
`GET /` lists the streams. Each part carries its Content-Length, so a reader hands a frame out
as soon as it has arrived rather than at the next boundary. A thread per client.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

log = logging.getLogger(__name__)

BOUNDARY = "netfusionframe"
WAKE_S = 0.5
"""A client thread waiting for a frame checks this often whether the server is closing."""


class _Feed:
    """One camera's newest JPEG and its number; clients wait for a newer one."""

    def __init__(self) -> None:
        self.jpeg: bytes | None = None
        self.number = 0
        self.cond = threading.Condition()

    def put(self, jpeg: bytes) -> None:
        with self.cond:
            self.jpeg, self.number = jpeg, self.number + 1
            self.cond.notify_all()

    def after(self, number: int, timeout_s: float) -> tuple[int, bytes | None]:
        """The frame after `number` (its number and bytes), or (number, None) at the timeout."""
        with self.cond:
            self.cond.wait_for(lambda: self.number > number and self.jpeg is not None, timeout=timeout_s)
            if self.number > number and self.jpeg is not None:
                return self.number, self.jpeg
            return number, None


class MjpegServer:
    """Serve `cameras` on http://HOST:PORT/<camera>.mjpg (port 0: the OS picks one)."""

    def __init__(self, cameras: Iterable[str], host: str = "127.0.0.1", port: int = 0) -> None:
        self.feeds = {cam: _Feed() for cam in cameras}
        self.closing = threading.Event()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                server._answer(self)

            def log_message(self, format: str, *args: object) -> None:
                log.debug("%s " + format, self.address_string(), *args)

        self.httpd = ThreadingHTTPServer((host, port), Handler)
        self.httpd.daemon_threads = True
        self.host, self.port = host, int(self.httpd.server_address[1])
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="mjpeg", daemon=True)

    @property
    def urls(self) -> dict[str, str]:
        """camera -> its stream's URL."""
        return {cam: stream_url(self.host, self.port, cam) for cam in self.feeds}

    def start(self) -> MjpegServer:
        self._thread.start()
        return self

    def publish(self, camera: str, jpeg: bytes) -> None:
        """A newly rendered frame of `camera` (JPEG bytes) for its clients."""
        self.feeds[camera].put(jpeg)

    def close(self) -> None:
        self.closing.set()
        self.httpd.shutdown()
        self.httpd.server_close()
        self._thread.join(timeout=2.0)

    def _answer(self, h: BaseHTTPRequestHandler) -> None:
        path = h.path.split("?", 1)[0]
        if path == "/":
            body = "".join(f"{u}\n" for u in self.urls.values()).encode()
            h.send_response(200)
            h.send_header("Content-Type", "text/plain; charset=utf-8")
            h.send_header("Content-Length", str(len(body)))
            h.end_headers()
            h.wfile.write(body)
            return
        camera = path.removeprefix("/").removesuffix(".mjpg")
        feed = self.feeds.get(camera) if path.endswith(".mjpg") else None
        if feed is None:
            h.send_error(404, f"no stream {path} (streams: {', '.join(self.urls.values())})")
            return
        h.send_response(200)
        h.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        h.send_header("Cache-Control", "no-cache")
        h.end_headers()
        number = max(0, feed.number - 1)  # the newest frame at once, then each new one
        try:
            while not self.closing.is_set():
                number, jpeg = feed.after(number, WAKE_S)
                if jpeg is None:
                    continue
                h.wfile.write(f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                              f"Content-Length: {len(jpeg)}\r\n\r\n".encode() + jpeg + b"\r\n")
                h.wfile.flush()
        except (BrokenPipeError, ConnectionResetError):
            pass  # the client went away


def stream_url(host: str, port: int, camera: str) -> str:
    """The URL a camera's stream is served at (one fact for the server and the launcher)."""
    return f"http://{host}:{port}/{camera}.mjpg"
