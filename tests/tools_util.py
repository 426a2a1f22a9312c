"""Independent checkers the export tests run on our files, installed by ``.ci/run``.

* pxr's ARKit compliance checker: ``UsdUtils.ComplianceChecker`` is gone from the
  ``usd-core`` the project uses, so ``.ci/run`` keeps an older ``usd-core`` that still has it
  in its own virtual environment, ``tools/usd-arkit``.
* The Khronos glTF validator (npm ``gltf-validator``) under ``tools/web/node_modules``.

Each helper returns ``None`` when its tool is absent, so tests can skip with the reason.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
TOOLS = REPO / "tools"
ARKIT_PYTHON = TOOLS / "usd-arkit" / "bin" / "python"
WEB = TOOLS / "web"
GLTF_VALIDATOR = WEB / "node_modules" / "gltf-validator"

_ARKIT_SCRIPT = """
import json, sys
from pxr import UsdUtils
c = UsdUtils.ComplianceChecker(arkit=True)
c.CheckCompliance(sys.argv[1])
print(json.dumps({"errors": c.GetErrors(), "warnings": c.GetWarnings(),
                  "failed": c.GetFailedChecks()}))
"""

def arkit_missing() -> str | None:
    """Why the ARKit checker cannot run, or ``None``."""
    if not ARKIT_PYTHON.is_file():
        return f"pxr's ARKit compliance checker is not installed ({ARKIT_PYTHON}; see .ci/run)"
    return None


def arkit_check(path: Path) -> dict[str, list[str]]:
    """Run ``UsdUtils.ComplianceChecker(arkit=True)`` on a file: errors, warnings, failed."""
    out = subprocess.run([str(ARKIT_PYTHON), "-c", _ARKIT_SCRIPT, str(path)],
                         capture_output=True, text=True, timeout=300, check=True)
    result: dict[str, list[str]] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def gltf_validator_missing() -> str | None:
    """Why the Khronos glTF validator cannot run, or ``None``."""
    if shutil.which("node") is None:
        return "node is not installed (the glTF validator runs on Node.js)"
    if not GLTF_VALIDATOR.is_dir():
        return f"npm gltf-validator is not installed ({GLTF_VALIDATOR}; see .ci/run)"
    return None


def gltf_validate(path: Path) -> dict[str, Any]:
    """The Khronos validator's report of a ``.glb`` (its JSON, ``issues`` holds the counts)."""
    out = subprocess.run(["node", str(WEB / "validate_gltf.js"), str(path)], cwd=WEB,
                         capture_output=True, text=True, timeout=300, check=True)
    report: dict[str, Any] = json.loads(out.stdout)
    return report


TILESET_READER = WEB / "read_tileset.mjs"
TILES_PAGE = WEB / "tiles_view.html"
_WEB_MODULES = ("three", "3d-tiles-renderer", "@loaders.gl/3d-tiles")


def web_modules_missing() -> str | None:
    """Why the 3D Tiles readers (loaders.gl, three.js, 3d-tiles-renderer) cannot run."""
    if shutil.which("node") is None:
        return "node is not installed (the 3D Tiles readers run on Node.js)"
    absent = [m for m in _WEB_MODULES if not (WEB / "node_modules" / m).is_dir()]
    if absent:
        return f"npm packages {absent} are not installed under {WEB}/node_modules (see .ci/run)"
    return None


def read_tileset(path: Path) -> dict[str, Any]:
    """loaders.gl's view of a ``tileset.json`` and its contents (``read_tileset.mjs``)."""
    out = subprocess.run(["node", str(TILESET_READER), str(path)], cwd=WEB,
                         capture_output=True, text=True, timeout=300)
    if out.returncode != 0:
        raise AssertionError(f"loaders.gl could not read {path}: {out.stderr.strip()}")
    report: dict[str, Any] = json.loads(out.stdout)
    return report


def chromium() -> str | None:
    """Path of a Chromium executable, or ``None``."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        exe = shutil.which(name)
        if exe is not None:
            return exe
    return None


def screenshot_tileset(tiles_dir: Path, png: Path, size: tuple[int, int] = (800, 600),
                       timeout_s: float = 180.0) -> str:
    """Serve ``tiles_view.html`` and ``tiles_dir`` on 127.0.0.1, open the page in headless
    Chromium (software GL) and save a screenshot into ``png`` once the page says it is ready.

    The server maps ``/tiles/`` to ``tiles_dir`` and everything else to ``tools/web``; it
    runs in a thread for the length of the call. Chromium is driven through the DevTools
    protocol on a pipe (``--remote-debugging-pipe``: JSON messages ending in NUL on file
    descriptors 3 and 4), which waits for the page's title ``ready: N`` before the capture.

    Returns:
        The page's last title (``ready: N`` with N models loaded).

    Raises:
        AssertionError: When the page is not ready within ``timeout_s``.
    """
    import base64
    import functools
    import http.server
    import os
    import tempfile
    import threading
    import time
    import urllib.parse

    class Handler(http.server.SimpleHTTPRequestHandler):
        def translate_path(self, path: str) -> str:
            p = urllib.parse.urlparse(path).path
            if p.startswith("/tiles/"):
                return str(tiles_dir / urllib.parse.unquote(p[len("/tiles/"):]))
            return super().translate_path(path)

        def log_message(self, format: str, *args: Any) -> None:
            pass

    exe = chromium()
    assert exe is not None
    server = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(Handler, directory=str(WEB)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    to_browser_r, to_browser_w = os.pipe()
    from_browser_r, from_browser_w = os.pipe()
    proc = None
    try:
        port = server.server_address[1]
        url = (f"http://127.0.0.1:{port}/tiles_view.html?tileset=/tiles/tileset.json"
               f"&w={size[0]}&h={size[1]}")
        with tempfile.TemporaryDirectory() as profile:
            cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu-sandbox",
                   "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                   "--ignore-gpu-blocklist", "--hide-scrollbars", "--mute-audio",
                   "--no-first-run", f"--user-data-dir={profile}",
                   f"--window-size={size[0]},{size[1]}", "--remote-debugging-pipe",
                   "about:blank"]

            def fds() -> None:
                os.dup2(to_browser_r, 3)
                os.dup2(from_browser_w, 4)

            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                    preexec_fn=fds, pass_fds=(3, 4))
            os.close(to_browser_r)
            os.close(from_browser_w)
            cdp = _Cdp(to_browser_w, from_browser_r)
            target = cdp.call("Target.createTarget", {"url": url})["targetId"]
            session = cdp.call("Target.attachToTarget",
                               {"targetId": target, "flatten": True})["sessionId"]
            title, end = "", time.monotonic() + timeout_s
            while time.monotonic() < end:
                r = cdp.call("Runtime.evaluate", {"expression": "document.title",
                                                  "returnByValue": True}, session)
                title = str(r["result"].get("value", ""))
                if title.startswith("ready"):
                    break
                time.sleep(0.5)
            else:
                raise AssertionError(f"the 3D Tiles page was not ready in {timeout_s} s "
                                     f"(title {title!r})")
            shot = cdp.call("Page.captureScreenshot", {"format": "png"}, session)
            png.parent.mkdir(parents=True, exist_ok=True)
            png.write_bytes(base64.b64decode(shot["data"]))
            cdp.send("Browser.close", {})
            proc.wait(timeout=30)
            return title
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        for fd in (to_browser_w, from_browser_r):
            try:
                os.close(fd)
            except OSError:
                pass
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


class _Cdp:
    """A minimal DevTools protocol client over Chromium's debugging pipe."""

    def __init__(self, write_fd: int, read_fd: int) -> None:
        self._w, self._r = write_fd, read_fd
        self._next = 0
        self._buf = b""

    def send(self, method: str, params: dict[str, Any], session: str | None = None) -> int:
        import os

        self._next += 1
        msg: dict[str, Any] = {"id": self._next, "method": method, "params": params}
        if session is not None:
            msg["sessionId"] = session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        return self._next

    def call(self, method: str, params: dict[str, Any],
             session: str | None = None) -> dict[str, Any]:
        """Send a command and return its ``result`` (events in between are dropped)."""
        import os

        want = self.send(method, params, session)
        while True:
            while b"\0" not in self._buf:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise AssertionError(f"Chromium closed the DevTools pipe during {method}")
                self._buf += chunk
            raw, self._buf = self._buf.split(b"\0", 1)
            msg = json.loads(raw)
            if msg.get("id") == want:
                if "error" in msg:
                    raise AssertionError(f"DevTools {method}: {msg['error']}")
                result: dict[str, Any] = msg.get("result", {})
                return result
