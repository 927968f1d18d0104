#!/usr/bin/env python3
"""The web page in a real browser: headless Chromium (software WebGL) opens
web/dist/index.html?smoke=1 from a local server, where an NPC speaks as soon as the model is
loaded. Passes when the page's console says `first motion <N> ms` and `bones moved`; saves a
screenshot and prints what the page reported (engine load, first motion, frame times).

    python3 tools/web_smoke.py [--dist web/dist] [--gl webgl2|webgpu] [--screenshot target/web_smoke.png]

Chromium is driven over its DevTools protocol with the standard library only (a WebSocket
client of a few lines), so the check needs nothing but python3 and Debian's chromium.
"""

import argparse
import base64
import functools
import http.server
import json
import os
import re
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request


class WebSocket:
    """A minimal client WebSocket (RFC 6455): text frames out, whole messages in."""

    def __init__(self, url):
        m = re.match(r"ws://([^/:]+):(\d+)(/.*)", url)
        host, port, path = m.group(1), int(m.group(2)), m.group(3)
        self.sock = socket.create_connection((host, port), timeout=5)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        if b" 101 " not in head.split(b"\r\n")[0]:
            raise RuntimeError(f"no WebSocket: {head!r}")

    def _read(self, n):
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("the browser closed the connection")
            buf += chunk
        return buf

    def send(self, text):
        data = text.encode()
        header = bytes([0x81])
        n = len(data)
        if n < 126:
            header += bytes([0x80 | n])
        elif n < 1 << 16:
            header += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            header += bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        self.sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def recv(self, timeout):
        """The next whole message, or None when nothing came within `timeout` seconds."""
        self.sock.settimeout(timeout)
        try:
            first = self._read(2)
        except socket.timeout:
            return None
        self.sock.settimeout(30)
        message = b""
        while True:
            fin, op, n = first[0] & 0x80, first[0] & 0x0F, first[1] & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            payload = self._read(n)
            if op == 0x8:
                raise ConnectionError("the browser closed the connection")
            if op in (0x0, 0x1, 0x2):
                message += payload
            if fin and op in (0x0, 0x1, 0x2):
                return message.decode("utf-8", "replace")
            first = self._read(2)


class Page:
    """One tab over the DevTools protocol: commands, and the console lines it logged."""

    def __init__(self, ws):
        self.ws, self.next_id, self.console, self.workers = ws, 0, [], []

    def call(self, method, session=None, **params):
        self.next_id += 1
        want = self.next_id
        msg = {"id": want, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        self.ws.send(json.dumps(msg))
        while True:
            msg = self.pump(60)
            if msg is None:
                raise TimeoutError(method)
            if msg.get("id") == want:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def pump(self, timeout):
        """Reads one message; console lines and exceptions are recorded as they come."""
        raw = self.ws.recv(timeout)
        if raw is None:
            return None
        msg = json.loads(raw)
        method = msg.get("method")
        if method == "Target.attachedToTarget" and msg["params"]["targetInfo"]["type"] == "worker":
            self.workers.append(msg["params"]["sessionId"])
        if method == "Runtime.consoleAPICalled":
            args = msg["params"].get("args", [])
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in args)
            # Bevy's log styles its level with %c: drop the markers and the style strings.
            text = re.sub(r"\s*(color|font-weight|background)[^ ]*:[^ ]*;?", "", text.replace("%c", ""))
            self.console.append(text)
            print(f"console: {text}", flush=True)
        elif method == "Runtime.exceptionThrown":
            d = msg["params"]["exceptionDetails"]
            text = d.get("exception", {}).get("description") or d.get("text", "")
            self.console.append(f"exception: {text}")
            print(f"exception: {text}", flush=True)
        return msg


def print_profile(profile, top=30):
    """The functions with the most samples of their own, and with their callees."""
    nodes = {n["id"]: n for n in profile["nodes"]}
    parent = {c: n["id"] for n in profile["nodes"] for c in n.get("children", [])}
    own, total = {}, {}
    for s in profile["samples"]:
        name = nodes[s]["callFrame"]["functionName"] or "(anonymous)"
        own[name] = own.get(name, 0) + 1
        seen, node = set(), s
        while node is not None:
            fn = nodes[node]["callFrame"]["functionName"] or "(anonymous)"
            if fn not in seen:
                seen.add(fn)
                total[fn] = total.get(fn, 0) + 1
            node = parent.get(node)
    n = max(len(profile["samples"]), 1)
    print(f"profile: {n} samples")
    for title, table in [("self", own), ("with callees", total)]:
        print(f"-- {title}")
        for name, k in sorted(table.items(), key=lambda kv: -kv[1])[:top]:
            print(f"{100 * k / n:5.1f}%  {name[:150]}")


def serve(directory):
    """A static server for `directory` on a free port (wasm as application/wasm)."""

    class Handler(http.server.SimpleHTTPRequestHandler):
        extensions_map = {
            **http.server.SimpleHTTPRequestHandler.extensions_map,
            ".wasm": "application/wasm",
            ".js": "text/javascript",
        }

        def log_message(self, *args):
            pass

    handler = functools.partial(Handler, directory=directory)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dist", default="web/dist")
    ap.add_argument("--screenshot", default="target/web_smoke.png")
    ap.add_argument("--timeout", type=float, default=300, help="seconds to wait for the page")
    ap.add_argument("--browser", default=shutil.which("chromium") or "chromium")
    ap.add_argument("--gl", choices=["webgl2", "webgpu"], default="webgl2",
                    help="the renderer the page in --dist was built with (web/build.sh [webgl2|webgpu])")
    ap.add_argument("--browser-flag", action="append", default=[], help="one more Chromium switch (repeatable)")
    ap.add_argument("--window", default="1280,720", help="the browser window's size, WIDTH,HEIGHT (software WebGL's frame time grows with it)")
    ap.add_argument("--profile", help="write a CPU profile of the page until its first line is generated (.cpuprofile)")
    ap.add_argument("--profile-worker", help="the same for the model's Web Worker (.cpuprofile)")
    opts = ap.parse_args()
    if not os.path.exists(os.path.join(opts.dist, "index.html")):
        sys.exit(f"{opts.dist}/index.html is missing: run web/build.sh first")
    server = serve(opts.dist)
    url = f"http://127.0.0.1:{server.server_address[1]}/index.html?smoke=1"
    webgpu = ["--enable-unsafe-webgpu", "--use-webgpu-adapter=swiftshader"] if opts.gl == "webgpu" else []
    webgpu += opts.browser_flag
    profile = tempfile.mkdtemp(prefix="pg-chromium-")
    browser = subprocess.Popen(
        [
            opts.browser,
            "--headless=new",
            "--no-sandbox",
            "--no-first-run",
            f"--user-data-dir={profile}",
            "--remote-debugging-port=0",
            # WebGL2 on the CPU: ANGLE over SwiftShader.
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--ignore-gpu-blocklist",
            *webgpu,
            f"--window-size={opts.window}",
            # A background tab's timers and frames are throttled; this one is watched.
            "--disable-background-timer-throttling",
            "--disable-renderer-backgrounding",
            "--autoplay-policy=no-user-gesture-required",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        port = None
        deadline = time.time() + 60
        while port is None and time.time() < deadline:
            line = browser.stderr.readline()
            m = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
            if m:
                port = int(m.group(1))
            elif not line and browser.poll() is not None:
                break
        if port is None:
            sys.exit("chromium did not start its DevTools endpoint")
        threading.Thread(target=lambda: [None for _ in browser.stderr], daemon=True).start()
        targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list"))
        tab = next(t for t in targets if t.get("type") == "page")
        page = Page(WebSocket(tab["webSocketDebuggerUrl"]))
        page.call("Runtime.enable")
        page.call("Page.enable")
        if opts.profile:
            page.call("Profiler.enable")
            page.call("Profiler.setSamplingInterval", interval=500)
            page.call("Profiler.start")
        if opts.profile_worker:
            # The worker starts paused until its profiler runs (flattened sessions on this socket).
            page.call("Target.setAutoAttach", autoAttach=True, waitForDebuggerOnStart=True, flatten=True)
        started = time.time()
        page.call("Page.navigate", url=url)
        if opts.profile_worker:
            while not page.workers and time.time() < started + 60:
                page.pump(1.0)
            worker = page.workers[0]
            page.call("Profiler.enable", session=worker)
            page.call("Profiler.setSamplingInterval", session=worker, interval=200)
            page.call("Profiler.start", session=worker)
            page.call("Runtime.runIfWaitingForDebugger", session=worker)

        def seen(pattern):
            return next((m for m in (re.search(pattern, c) for c in page.console) if m), None)

        end = started + opts.timeout
        while time.time() < end and not (seen(r"first motion (\d+) ms") and seen(r"bones moved")):
            if seen(r"^exception: |panicked at|engine failed|Quitting the application"):
                break
            page.pump(1.0)
        first, moved = seen(r"first motion (\d+) ms"), seen(r"bones moved")
        # The frame-time report comes when the line has finished generating.
        while time.time() < end and first and not seen(r"frame time while generating"):
            page.pump(1.0)
        if opts.profile:
            profile_out = page.call("Profiler.stop")["profile"]
            with open(opts.profile, "w") as f:
                json.dump(profile_out, f)
            print_profile(profile_out)
        if opts.profile_worker:
            profile_out = page.call("Profiler.stop", session=page.workers[0])["profile"]
            with open(opts.profile_worker, "w") as f:
                json.dump(profile_out, f)
            print_profile(profile_out)
        os.makedirs(os.path.dirname(opts.screenshot) or ".", exist_ok=True)
        shot = page.call("Page.captureScreenshot", format="png")
        with open(opts.screenshot, "wb") as f:
            f.write(base64.b64decode(shot["data"]))
        print(f"screenshot: {opts.screenshot}")
        for label, pattern in [
            ("build", r"page: the (\w+) build"),
            ("wasm started", r"wasm started (\d+) ms"),
            ("engine ready", r"engine ready (\d+) ms"),
            ("first motion", r"first motion (\d+) ms"),
            ("frames", r"frame time while generating: (.*)"),
        ]:
            m = seen(pattern)
            print(f"{label}: {m.group(1) if m else 'not reported'}")
        print(f"wall time from navigation: {time.time() - started:.1f} s")
        if not (first and moved):
            sys.exit("the page did not report " + " and ".join(
                w for w, ok in [("first motion", first), ("bones moved", moved)] if not ok))
        build = seen(r"page: the (\w+) build")
        if not build or build.group(1).lower() != opts.gl:
            sys.exit(f"the page loaded {build.group(1) if build else 'no'} build, not {opts.gl}")
    finally:
        browser.kill()
        server.shutdown()
        shutil.rmtree(profile, ignore_errors=True)


if __name__ == "__main__":
    main()
