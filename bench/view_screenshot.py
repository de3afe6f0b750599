#!/usr/bin/env python
"""Screenshot a `gwdata view` recording in Rerun's web viewer, served locally, with headless Chromium.

    gwdata view bench_out/view/converted/openscene --clip KEY --out one.rrd
    python bench/view_screenshot.py one.rrd --out docs/images/view-openscene.png

1. ``rerun --web-viewer`` (the rerun-sdk wheel's own CLI) serves the web viewer and the recording on 127.0.0.1;
   nothing leaves the machine.
2. Headless Chromium (Debian's ``chromium`` package) with the brief's flags and a fresh profile opens it with
   ``renderer=webgl``. There is no GPU here: WebGL runs on SwiftShader (``--use-angle=swiftshader
   --enable-unsafe-swiftshader``), and the viewer says "Software rasterizer" in its top bar.
3. ``--screenshot`` would fire at the page's load event, long before the viewer has fetched the recording and
   drawn it (it captured "Starting viewer..."), and ``--virtual-time-budget`` does not advance the viewer's
   WebAssembly start-up. So the script drives Chromium over the DevTools protocol (a minimal local WebSocket
   client, below): navigate, wait ``--wait`` seconds of real time, ``Page.captureScreenshot``.

The view shown is the recording's blueprint (gwdata.view.record.blueprint): one 3-D view per clip, eye behind
and above the ego, time cursor at the end of the clip, where every frame's point map is on screen.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout: float):
    end = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                return r.read()
        except OSError:
            if time.monotonic() > end:
                raise
            time.sleep(0.3)


class DevTools:
    """Just enough of a WebSocket client (RFC 6455: masked text frames out, unfragmented or continued frames in)
    to send DevTools commands to a local Chromium page and read their replies."""

    def __init__(self, ws_url: str):
        u = urllib.parse.urlparse(ws_url)
        self.sock = socket.create_connection((u.hostname, u.port), timeout=120)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {u.path} HTTP/1.1\r\nHost: {u.netloc}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
                           ).encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            self.buf += self.sock.recv(4096)
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise RuntimeError(f"DevTools refused the WebSocket upgrade: {head[:200]!r}")
        self.next_id = 0

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise RuntimeError("DevTools closed the connection")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def _message(self) -> dict:
        data = b""
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            data += self._read(n)
            if b0 & 0x80:
                return json.loads(data)

    def call(self, method: str, **params) -> dict:
        self.next_id += 1
        payload = json.dumps({"id": self.next_id, "method": method, "params": params}).encode()
        n = len(payload)
        size = bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
        mask = os.urandom(4)
        self.sock.sendall(bytes([0x81]) + size + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
        while True:
            m = self._message()
            if m.get("id") == self.next_id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})


def screenshot(rrd: Path, out: Path, wait_s: float, size=(1600, 1000)) -> None:
    rerun = shutil.which("rerun")
    chromium = shutil.which("chromium")
    if not rerun or not chromium:
        sys.exit("needs the rerun CLI (pip install -r requirements-view.txt) and chromium (apt-get install chromium)")
    web, grpc, devtools = free_port(), free_port(), free_port()
    # the rerun CLI may send anonymous usage data where a network is reachable; `rerun analytics disable` opts out
    procs = []
    with tempfile.TemporaryDirectory() as profile:
        try:
            procs.append(subprocess.Popen([rerun, "--web-viewer", "--web-viewer-port", str(web), "--port", str(grpc),
                                           "--renderer", "webgl", str(rrd)], stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL, start_new_session=True))
            wait_http(f"http://127.0.0.1:{web}/", 60)
            procs.append(subprocess.Popen([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                                           f"--window-size={size[0]},{size[1]}",
                                           f"--remote-debugging-port={devtools}", "about:blank"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True))
            pages = json.loads(wait_http(f"http://127.0.0.1:{devtools}/json", 60))
            page = next(p for p in pages if p["type"] == "page")
            dt = DevTools(page["webSocketDebuggerUrl"])
            relay = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/relay", safe="")
            dt.call("Page.enable")
            dt.call("Page.navigate", url=f"http://127.0.0.1:{web}/?url={relay}&renderer=webgl")
            time.sleep(wait_s)
            png = base64.b64decode(dt.call("Page.captureScreenshot", format="png")["data"])
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(png)
        finally:
            # each was started in its own session: end the whole group (the `rerun` script runs the viewer binary
            # as a child, Chromium its renderers)
            for p in reversed(procs):
                for sig in (signal.SIGTERM, signal.SIGKILL):
                    try:
                        os.killpg(p.pid, sig)
                        p.wait(10)
                        break
                    except ProcessLookupError:
                        break
                    except subprocess.TimeoutExpired:
                        continue
    print(f"wrote {out} ({len(png):,} bytes)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--wait", type=float, default=60.0, help="seconds for the viewer to load and draw")
    args = ap.parse_args()
    screenshot(args.rrd, args.out, args.wait)


if __name__ == "__main__":
    main()
