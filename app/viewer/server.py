"""One port for everything: FastAPI serves viser's page, proxies its websocket, the API and static/.

viser is its own websockets server (own thread and event loop) and cannot be mounted in an
ASGI app, so it listens on an internal 127.0.0.1 port and this app forwards the browser's
websocket (subprotocol ``viser-v<version>``) to it byte for byte. The page itself is viser's
single-file client (``viser/client/build/index.html``) with our title, favicon and stylesheet.
"""

from __future__ import annotations

import asyncio
import contextlib
import gzip
import io
import logging
import re
import shutil
import socket
import tempfile
import threading
from pathlib import Path

import viser
import websockets
import websockets.asyncio.client
from fastapi import FastAPI, Request, WebSocket
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.websockets import WebSocketDisconnect, WebSocketState

from gvio.app import STATIC_DIR
from gvio.app.config import GvioConfig
from gvio.app.errors import LogError, UserError
from gvio.app.viewer.replay import ReplaySession, default_pipeline_factory

log = logging.getLogger(__name__)

VISER_INDEX = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
DEFAULT_MAX_UPLOAD_MB = 512


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free right now on ``host``."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _page_html() -> bytes:
    """viser's client page with our title, favicon and stylesheet."""
    html = VISER_INDEX.read_text(encoding="utf-8")
    html = re.sub(r'<link\s+rel="icon"\s+href="data:image/svg\+xml[^"]*"\s*/>', "", html, count=1)
    head = (
        '<title>gvio viewer</title>\n    <link rel="icon" type="image/svg+xml" href="/static/favicon.svg" />\n'
        '    <link rel="stylesheet" href="/static/gvio.css" />'
    )
    html = html.replace("<title>Viser</title>", head, 1)
    return html.encode("utf-8")


class ViewerApp:
    """The running viewer: replay session, internal viser server, scene and the FastAPI app."""

    def __init__(
        self,
        log_path: str | Path,
        config: GvioConfig | None = None,
        speed: float = 1.0,
        logs_dir: str | Path | None = None,
        max_upload_mb: float = DEFAULT_MAX_UPLOAD_MB,
        pipeline_factory=default_pipeline_factory,
        autoplay: bool = False,
        with_scene: bool = True,
        odom_source: str = "auto",
    ) -> None:
        from gvio.app.viewer.scene import ViewerScene

        self.config = config or GvioConfig()
        self.logs_dir = Path(logs_dir).resolve() if logs_dir else None
        if self.logs_dir is not None and not self.logs_dir.is_dir():
            raise UserError(f"--logs-dir {logs_dir}: not a directory")
        self.max_upload_bytes = int(max_upload_mb * 1024 * 1024)
        self.upload_dir = Path(tempfile.mkdtemp(prefix="gvio-uploads-"))
        self._upload_lock = threading.Lock()
        self.session = ReplaySession(
            log_path, self.config, speed=speed, pipeline_factory=pipeline_factory, odom_source=odom_source
        )
        self.viser_port = free_port()
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints its internal URL: not for users
            self.viser = viser.ViserServer(host="127.0.0.1", port=self.viser_port, label="gvio", verbose=False)
        self.viser_port = self.viser.get_port()  # viser silently moves on if the port was taken
        self.scene = ViewerScene(self.viser, self) if with_scene else None
        self.page = _page_html()
        self.page_gz = gzip.compress(self.page, compresslevel=6)
        self.app = create_app(self)
        if autoplay:
            self.session.play()

    # ---- logs ----------------------------------------------------------------------------
    def list_logs(self) -> list[dict]:
        """Logs that can be opened by name: ``*.mcap`` in --logs-dir, then this server's uploads."""
        out: list[dict] = []
        if self.logs_dir is not None:
            for p in sorted(self.logs_dir.iterdir()):
                if p.is_file() and p.suffix.lower() == ".mcap":
                    out.append({"name": p.name, "source": "logs_dir", "size_bytes": p.stat().st_size, "_path": p})
        for p in sorted(self.upload_dir.iterdir()):
            out.append({"name": f"uploaded/{p.name}", "source": "upload", "size_bytes": p.stat().st_size, "_path": p})
        return out

    def resolve_log_name(self, name: str) -> Path:
        """Path of a listed log; names are looked up in the listing, never joined to a path."""
        if not name or "\\" in name or ".." in name.split("/") or name.startswith("/"):
            raise UserError(f"log name {name!r}: not a plain name from the list (no paths)")
        for entry in self.list_logs():
            if entry["name"] == name:
                return entry["_path"]
        raise FileNotFoundError(name)

    def open_log_by_name(self, name: str):
        path = self.resolve_log_name(name)
        return self.session.open_log(path, name=name)

    def store_upload(self, filename: str, read_chunk, declared_size: int | None = None) -> Path:
        """Write an uploaded log (size-limited, MCAP magic checked) and open it.

        ``read_chunk(n) -> bytes`` reads the upload. Raises ``UploadError`` (with an HTTP status)
        for a file that is too large or not MCAP, ``LogError`` for an unreadable MCAP.
        """
        from gvio.app.logio.reader import MCAP_MAGIC

        if declared_size is not None and declared_size > self.max_upload_bytes:
            raise UploadError(
                413, f"upload {filename!r}: {declared_size} bytes exceeds the limit of {self.max_upload_bytes} bytes"
            )
        stem = re.sub(r"[^A-Za-z0-9._-]", "_", Path(filename or "upload").name).strip("._") or "upload"
        if not stem.lower().endswith(".mcap"):
            stem += ".mcap"
        with self._upload_lock:
            dest = self.upload_dir / stem
            i = 1
            while dest.exists():
                dest = self.upload_dir / f"{Path(stem).stem}-{i}.mcap"
                i += 1
            total = 0
            try:
                with open(dest, "wb") as f:
                    head = read_chunk(len(MCAP_MAGIC))
                    if head != MCAP_MAGIC:
                        what = "empty" if not head else "not an MCAP file (bad magic bytes)"
                        raise UploadError(415, f"upload {filename!r}: {what}")
                    f.write(head)
                    total = len(head)
                    while True:
                        chunk = read_chunk(1 << 20)
                        if not chunk:
                            break
                        total += len(chunk)
                        if total > self.max_upload_bytes:
                            raise UploadError(
                                413, f"upload {filename!r}: larger than the limit of {self.max_upload_bytes} bytes"
                            )
                        f.write(chunk)
            except BaseException:
                dest.unlink(missing_ok=True)
                raise
        try:
            self.session.open_log(dest, name=f"uploaded/{dest.name}")
        except (LogError, UserError):
            dest.unlink(missing_ok=True)
            raise
        return dest

    def close(self) -> None:
        if self.scene is not None:
            self.scene.close()
        self.session.close()
        with contextlib.suppress(Exception), contextlib.redirect_stdout(io.StringIO()):
            self.viser.stop()
        shutil.rmtree(self.upload_dir, ignore_errors=True)


class UploadError(UserError):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def create_app(viewer: ViewerApp) -> FastAPI:
    """The FastAPI app: page at /, websocket proxy at /, API under /api, assets under /static."""
    from gvio.app.viewer.api import build_router
    from gvio.app.viewer.exports import ExportError

    app = FastAPI(
        title="gvio viewer API",
        description="Replay control, gating parameters, GNSS outages, trajectories and logs of the "
        "running gvio viewer. The 3D viewer at / acts on the same state.",
        version="1",
    )
    app.state.viewer = viewer

    @app.exception_handler(ExportError)
    async def _export_error(_: Request, e: ExportError):
        return JSONResponse({"detail": str(e)}, status_code=e.status)

    @app.exception_handler(UploadError)
    async def _upload_error(_: Request, e: UploadError):
        return JSONResponse({"detail": str(e)}, status_code=e.status)

    @app.exception_handler(LogError)
    async def _log_error(_: Request, e: LogError):
        return JSONResponse({"detail": str(e)}, status_code=422)

    @app.exception_handler(UserError)
    async def _user_error(_: Request, e: UserError):
        return JSONResponse({"detail": str(e)}, status_code=400)

    @app.middleware("http")
    async def _upload_size_limit(request: Request, call_next):
        # Refuse an oversized upload before its body is read (when the client declares its size).
        if request.url.path == "/api/logs/upload":
            declared = request.headers.get("content-length")
            if declared and declared.isdigit() and int(declared) > viewer.max_upload_bytes + (1 << 16):
                return JSONResponse(
                    {"detail": f"upload of {declared} bytes exceeds the limit of {viewer.max_upload_bytes} bytes"},
                    status_code=413,
                )
        return await call_next(request)

    app.include_router(build_router(viewer), prefix="/api")
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def index(request: Request) -> Response:
        headers = {"Cache-Control": "no-cache"}
        if "gzip" in request.headers.get("accept-encoding", ""):
            headers["Content-Encoding"] = "gzip"
            return Response(viewer.page_gz, media_type="text/html; charset=utf-8", headers=headers)
        return Response(viewer.page, media_type="text/html; charset=utf-8", headers=headers)

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> Response:
        return Response((STATIC_DIR / "favicon.svg").read_bytes(), media_type="image/svg+xml")

    @app.websocket("/")
    async def viser_proxy(ws: WebSocket) -> None:
        await proxy_websocket(ws, viewer.viser_port)

    return app


async def proxy_websocket(ws: WebSocket, upstream_port: int) -> None:
    """Forward a browser websocket to viser on 127.0.0.1:``upstream_port``, both ways."""
    protos = list(ws.scope.get("subprotocols") or [])
    proto = next((p for p in protos if p.startswith("viser-v")), None)
    if proto is None:
        await ws.close(code=1002, reason="expected subprotocol viser-v<version>")
        return
    try:
        upstream = await websockets.asyncio.client.connect(
            f"ws://127.0.0.1:{upstream_port}",
            subprotocols=[proto],
            max_size=None,
            compression=None,
            open_timeout=10,
            ping_interval=None,
        )
    except (TimeoutError, OSError, websockets.exceptions.WebSocketException) as e:
        log.warning("viser upstream unavailable: %s", e)
        await ws.close(code=1011, reason="viewer backend unavailable")
        return
    await ws.accept(subprotocol=upstream.subprotocol or proto)

    async def browser_to_viser() -> None:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            data = msg.get("bytes")
            if data is None:
                data = msg.get("text")
            if data is not None:
                await upstream.send(data)

    async def viser_to_browser() -> None:
        async for data in upstream:
            if isinstance(data, bytes):
                await ws.send_bytes(data)
            else:
                await ws.send_text(data)

    tasks = [asyncio.create_task(browser_to_viser()), asyncio.create_task(viser_to_browser())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        close_code = upstream.close_code
        await upstream.close()
        if ws.client_state == WebSocketState.CONNECTED:
            with contextlib.suppress(RuntimeError, WebSocketDisconnect):
                await ws.close(code=close_code or 1000)
