"""The technician's status page: one HTML page served by the cell over HTTP.

What a smart camera shows at the cell: the live height image with each object's box
and label, the last results, health and counters, the calibration report. One page
with inline JS and CSS (no build step, nothing from the internet) polls two JSON
endpoints and two images:

``GET /``                 the page
``GET /api/state``        the last status record, the objects in view, the last results
``GET /image.png``        the height image of the last frame, boxes and labels drawn
``GET /calibration.png``  the calibration report (:func:`tofcell.calib.report.render_report`)
                          of the last frame with an empty belt
``POST /api/check-calibration``  a drift check on the next frame
                          (:meth:`~tofcell.app.records.RunCommands.request_drift_check`);
                          only when ``status_page.token`` is set, and only with
                          the header ``X-Tofcell-Token: TOKEN``

A slow browser never slows the loop: the sink's calls only keep references (the last
frame report, the last status, a bounded deque of results); the server's threads
(:class:`http.server.ThreadingHTTPServer`, one per request, each with a socket
timeout) read them and render the images there, at most one per ``image_every_s``
(a client that asks more often gets the last one again). A client that never reads
holds only its own thread, until its socket times out.
"""

from __future__ import annotations

import hmac
import json
import logging
import math
import threading
import time
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib.resources import files
from typing import Annotated, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tofcell.app.records import FrameReport
from tofcell.app.sinks.base import SinkError
from tofcell.app.sinks.latest import Latest, LatestSink
from tofcell.app.sinks.mcaplog import status_record
from tofcell.calib.calibration import BeltCalibration
from tofcell.hw.settings import Between, Checked, Ge, Gt

log = logging.getLogger("tofcell.statuspage")

#: BGR of the boxes drawn on the height image: confirmed tracks, tracks before
#: confirmation, and every track while results are in doubt (the camera moved). The
#: page's own colours avoid them (a test finds the boxes in a screenshot by them)
BOX_BGR = (255, 0, 255)
UNCONFIRMED_BGR = (0, 200, 255)
DOUBT_BGR = (0, 0, 255)
#: heights above the belt mapped to the colour scale of the height image
IMAGE_RANGE_M = 0.25


@dataclass(frozen=True)
class StatusPageSection(Checked):
    """The technician's status page over HTTP (docs/statuspage.md)."""

    #: serve it (`tofcell run --status-page` or `--status-port N` turn it on)
    enabled: bool = False
    #: address to listen on (loopback: only this machine; a technician's laptop on the
    #: cell network needs the interface's address)
    bind: str = "127.0.0.1"
    #: TCP port (0: any free one, logged)
    port: Annotated[int, Between(0, 65535)] = 8080
    #: the secret the page's buttons (check calibration) send; empty: the page is
    #: read-only and no endpoint changes anything
    token: str = ""
    #: at most one height image rendered per this many seconds (clients that ask more
    #: often get the last one again)
    image_every_s: Annotated[float, Gt(0.0)] = 0.5
    #: the last results shown
    results_shown: Annotated[int, Ge(1)] = 20
    #: seconds a client's connection may stay silent (or not read) before it is closed
    client_timeout_s: Annotated[float, Gt(0.0)] = 10.0


def _finite(x: float) -> float | None:
    return round(x, 3) if math.isfinite(x) else None


class _Images:
    """Rendered PNGs cached for ``every_s`` (one render at a time)."""

    def __init__(self, every_s: float) -> None:
        self.every_s = every_s
        self._lock = threading.Lock()
        self._cache: dict[str, tuple[float, object, bytes]] = {}

    def get(self, name: str, key: object, render: Any) -> bytes | None:
        with self._lock:
            now = time.monotonic()
            hit = self._cache.get(name)
            if hit is not None and (hit[1] is key or now - hit[0] < self.every_s):
                return hit[2]
            png = render()
            if png is None:
                return None
            self._cache[name] = (now, key, png)
            return png


def height_image(report: FrameReport, cal: BeltCalibration) -> NDArray[np.uint8]:
    """BGR image of the frame: height above the belt in colour (0 .. IMAGE_RANGE_M,
    TURBO), the rest (invalid, below the belt) dark grey; each track in view outlined
    by its top face (its footprint rectangle in the belt frame at its height, projected
    into the image) and labelled with its id, kind and size."""
    h_m = cal.height_above_belt(report.frame.depth_m)
    ok = np.isfinite(h_m)
    scaled = np.clip(np.nan_to_num(h_m) / IMAGE_RANGE_M * 255, 0, 255).astype(np.uint8)
    img: NDArray[np.uint8] = np.asarray(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), np.uint8)
    belt = ok & (h_m < 0.005)
    img[belt] = img[belt] // 3  # the belt itself darker: the objects stand out
    img[~ok] = (40, 40, 40)
    scale = max(1, round(640 / img.shape[1]))
    if scale > 1:
        img = np.asarray(
            cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST), np.uint8
        )
    T_cam_from_belt = np.linalg.inv(cal.T_belt_from_camera)
    for t in report.tracks:
        c, s = math.cos(math.radians(t.yaw_deg)), math.sin(math.radians(t.yaw_deg))
        hl, hw = t.length_m / 2, t.width_m / 2
        corners = np.array(
            [
                [t.x_m + c * a - s * b, t.y_m + s * a + c * b, t.height_m, 1.0]
                for a, b in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
            ]
        )
        cam = (corners @ T_cam_from_belt.T)[:, :3]
        if np.any(cam[:, 2] <= 0):
            continue
        uv = cal.camera.project(cam) * scale
        poly = np.round(uv).astype(np.int32).reshape(-1, 1, 2)
        colour = DOUBT_BGR if report.in_doubt else BOX_BGR if t.confirmed else UNCONFIRMED_BGR
        cv2.polylines(img, [poly], True, colour, 2, cv2.LINE_8)
        label = (
            f"{t.track_id} {'box' if t.is_box else 'object'} {t.length_m * 1000:.0f}x"
            f"{t.width_m * 1000:.0f}x{t.height_m * 1000:.0f}"
        )
        (w, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        x0 = min(max(0, int(uv[:, 0].min())), img.shape[1] - w)
        y0 = max(14, int(uv[:, 1].min()) - 6)
        cv2.putText(img, label, (x0, y0), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3)
        cv2.putText(img, label, (x0, y0), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
    return np.asarray(img, dtype=np.uint8)


def _png(img: NDArray[np.uint8]) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise SinkError("status page: cannot encode a PNG")
    return bytes(buf.tobytes())


class StatusPage:
    """The HTTP server of the page, in its own thread; :attr:`port` where it listens."""

    def __init__(self, section: StatusPageSection, latest: Latest) -> None:
        self.section = section
        self.latest = latest
        self.images = _Images(section.image_every_s)
        page = self

        class Handler(_Handler):
            pass

        Handler.page = page
        Handler.timeout = section.client_timeout_s
        try:
            self.server = _Server((section.bind, section.port), Handler)
        except OSError as e:
            raise SinkError(
                f"status page: cannot listen on {section.bind}:{section.port}: {e.strerror or e}"
            ) from None
        self.port = int(self.server.server_address[1])
        self._thread = threading.Thread(
            target=self.server.serve_forever, args=(0.2,), name="status-page", daemon=True
        )
        self._thread.start()
        log.info(
            "status page on http://%s:%d/%s",
            section.bind,
            self.port,
            "" if not section.token else " (buttons need the token)",
        )

    def stop(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(5.0)

    # -- what the endpoints answer (in the server's threads) ---------------------------

    def state(self) -> dict[str, Any]:
        sh = self.latest
        report, status, stats = sh.report, sh.status, sh.stats
        out: dict[str, Any] = {
            "source": sh.source,
            "frames": sh.frames,
            "ended": sh.ended,
            "uptime_s": round((time.time_ns() - sh.started_ns) / 1e9, 1),
            "commands": bool(self.section.token) and sh.commands is not None,
            "results": list(sh.results)[::-1],
            "status": status_record(status) if status is not None else None,
        }
        if stats is not None:
            out["final"] = {"counters": stats.counters(), "summary": stats.summary()}
        if report is not None:
            fr = report.frame
            out["frame"] = {
                "counter": fr.counter,
                "reason": report.reason.value if report.reason is not None else None,
                "in_doubt": report.in_doubt,
                "belt_speed_mm_s": round(report.belt_speed_m_s * 1000, 1),
                "tracks": [
                    {
                        "track_id": t.track_id,
                        "kind": "box" if t.is_box else "object",
                        "confirmed": t.confirmed,
                        "length_mm": round(t.length_m * 1000, 1),
                        "width_mm": round(t.width_m * 1000, 1),
                        "height_mm": round(t.height_m * 1000, 1),
                        "x_mm": round(t.x_m * 1000, 1),
                        "y_mm": round(t.y_m * 1000, 1),
                    }
                    for t in report.tracks
                ],
            }
        cal = sh.calibration
        if cal is not None:
            out["calibration"] = {
                "belt_width_mm": round(cal.belt_width_m * 1000, 1),
                "distance_mm": round(cal.plane.offset * 1000, 1),
                **{k: _finite(float(v)) for k, v in cal.quality.items()},
            }
        return out

    def height_png(self) -> bytes | None:
        report, cal = self.latest.report, self.latest.calibration
        if report is None or cal is None:
            return None
        return self.images.get("height", report, lambda: _png(height_image(report, cal)))

    def calibration_png(self) -> bytes | None:
        from tofcell.calib.report import render_report

        cal = self.latest.calibration
        report = self.latest.empty or self.latest.report
        if report is None or cal is None:
            return None
        fr = report.frame
        return self.images.get(
            "calibration", report, lambda: _png(render_report(cal, fr.depth_m, fr.amplitude))
        )

    def check_calibration(self, token: str) -> HTTPStatus:
        if not self.section.token or self.latest.commands is None:
            return HTTPStatus.NOT_FOUND
        if not hmac.compare_digest(token.encode(), self.section.token.encode()):
            log.warning("status page: check-calibration refused (wrong token)")
            return HTTPStatus.FORBIDDEN
        self.latest.commands.request_drift_check()
        log.info("status page: drift check requested")
        return HTTPStatus.ACCEPTED


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    #: server_close() does not wait for the threads of clients that hang
    block_on_close = False

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A client that went away or timed out: logged (socketserver prints it)."""
        import sys

        log.debug("status page: client %s: %s", client_address, sys.exc_info()[1])


class _Handler(BaseHTTPRequestHandler):
    page: StatusPage
    server_version = "tofcell"

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("status page: %s %s", self.address_string(), format % args)

    def _send(self, code: int, body: bytes, ctype: str) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self) -> None:
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            self._send(200, _page_html(), "text/html; charset=utf-8")
        elif path == "/api/state":
            body = json.dumps(self.page.state()).encode()
            self._send(200, body, "application/json")
        elif path in ("/image.png", "/calibration.png"):
            png = self.page.height_png() if path == "/image.png" else self.page.calibration_png()
            if png is None:
                self._send(503, b"no frame yet\n", "text/plain")
            else:
                self._send(200, png, "image/png")
        else:
            self._send(404, b"not found\n", "text/plain")

    def do_POST(self) -> None:
        length = int(self.headers.get("Content-Length") or 0)
        if length:
            self.rfile.read(min(length, 4096))
        if self.path != "/api/check-calibration":
            self._send(404, b"not found\n", "text/plain")
            return
        code = self.page.check_calibration(self.headers.get("X-Tofcell-Token", ""))
        self._send(code, f"{code.phrase}\n".encode(), "text/plain")


_HTML: bytes | None = None


def _page_html() -> bytes:
    global _HTML
    if _HTML is None:
        _HTML = files("tofcell.app.sinks").joinpath("statuspage.html").read_bytes()
    return _HTML


class StatusPageSink(LatestSink):
    """Keeps the latest frame report, status and results for the page's server (the
    calls only assign references: no queue is needed, nothing here waits)."""

    name = "status_page"

    def __init__(self, section: StatusPageSection) -> None:
        super().__init__(section.results_shown)
        self.page = StatusPage(section, self.latest)

    @property
    def port(self) -> int:
        return self.page.port

    def close(self) -> None:
        self.page.stop()
