"""A real headless Chromium (Debian's ``chromium`` + ``chromium-driver``) driven over the W3C WebDriver
protocol with the standard library: no selenium, nothing downloaded at run time.

``Browser.open()`` starts chromedriver on a free port and one session with the flags that work in a
container (no sandbox, no GPU, nothing phoned home) and a fresh profile; ``close()`` ends both.
"""
import base64
import json
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any, List, Optional

ELEMENT = "element-6066-11e4-a52e-4f735466cecf"  # the W3C element reference key
KEYS = {"Shift": "\ue008", "ArrowLeft": "\ue012", "ArrowUp": "\ue013", "ArrowRight": "\ue014",
        "ArrowDown": "\ue015", "Home": "\ue011", "End": "\ue010", "Escape": "\ue00c", "Control": "\ue009",
        "Enter": "\ue007"}
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage"]


def find_chromium() -> Optional[str]:
    """Why a browser test cannot run here, or None when Chromium and its driver are installed."""
    missing = [b for b in ("chromium", "chromedriver") if shutil.which(b) is None]
    if missing:
        return ("%s not installed: run `make browser` (apt-get install chromium chromium-driver, as root)"
                % " and ".join(missing))
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class WebDriverError(RuntimeError):
    pass


class Browser:
    def __init__(self, driver: subprocess.Popen, port: int, profile: str) -> None:
        self._driver, self._base, self._profile = driver, "http://127.0.0.1:%d" % port, profile
        self.session = ""

    @classmethod
    def open(cls, width: int = 1440, height: int = 1000) -> "Browser":
        port = _free_port()
        driver = subprocess.Popen([shutil.which("chromedriver"), "--port=%d" % port],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        b = cls(driver, port, tempfile.mkdtemp(prefix="bp-chromium-"))
        deadline = time.monotonic() + 20
        while True:
            try:
                if b._call("GET", "/status").get("ready"):
                    break
            except (OSError, WebDriverError):
                pass
            if time.monotonic() > deadline:
                b.close()
                raise WebDriverError("chromedriver did not start")
            time.sleep(0.1)
        caps = {"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": {
            "binary": shutil.which("chromium"),
            "args": CHROMIUM_FLAGS + ["--user-data-dir=" + b._profile, "--window-size=%d,%d" % (width, height)]}}}}
        b.session = b._call("POST", "/session", caps)["sessionId"]
        return b

    def _call(self, method: str, path: str, body: Any = None, timeout: float = 30.0) -> Any:
        data = json.dumps(body).encode() if body is not None else (b"{}" if method == "POST" else None)
        req = urllib.request.Request(self._base + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return json.loads(r.read().decode() or "{}").get("value")
        except urllib.error.HTTPError as exc:
            detail = exc.read().decode(errors="replace")[:500]
            raise WebDriverError("%s %s: %s" % (method, path, detail)) from None

    def _s(self, path: str) -> str:
        return "/session/%s%s" % (self.session, path)

    # ---- the few commands the tests use
    def get(self, url: str) -> None:
        self._call("POST", self._s("/url"), {"url": url})

    def js(self, script: str, *args: Any) -> Any:
        return self._call("POST", self._s("/execute/sync"), {"script": script, "args": list(args)})

    def find(self, css: str) -> str:
        return self._call("POST", self._s("/element"), {"using": "css selector", "value": css})[ELEMENT]

    def click(self, css: str) -> None:
        self._call("POST", self._s("/element/%s/click" % self.find(css)))

    def text(self, css: str) -> str:
        return self._call("GET", self._s("/element/%s/text" % self.find(css)))

    def keys(self, *keys: str, hold: Optional[List[str]] = None) -> None:
        """Press each key in turn (names from KEYS or single characters), with ``hold`` keys held down."""
        hold = [KEYS[k] for k in (hold or [])]
        acts = [{"type": "keyDown", "value": h} for h in hold]
        for k in keys:
            v = KEYS.get(k, k)
            acts += [{"type": "keyDown", "value": v}, {"type": "keyUp", "value": v}]
        acts += [{"type": "keyUp", "value": h} for h in reversed(hold)]
        self._call("POST", self._s("/actions"), {"actions": [{"type": "key", "id": "kb", "actions": acts}]})
        self._call("DELETE", self._s("/actions"))

    def drag(self, css: str, x0: int, x1: int, y: int = 0) -> None:
        """Press the mouse at (x0, y) from the element's centre, move to (x1, y), release."""
        el = {ELEMENT: self.find(css)}
        acts = [{"type": "pointerMove", "origin": el, "x": x0, "y": y}, {"type": "pointerDown", "button": 0},
                {"type": "pointerMove", "origin": el, "x": (x0 + x1) // 2, "y": y, "duration": 50},
                {"type": "pointerMove", "origin": el, "x": x1, "y": y, "duration": 50},
                {"type": "pointerUp", "button": 0}]
        self._call("POST", self._s("/actions"), {"actions": [
            {"type": "pointer", "id": "mouse", "parameters": {"pointerType": "mouse"}, "actions": acts}]})
        self._call("DELETE", self._s("/actions"))

    def wait(self, script: str, timeout_s: float = 15.0, *args: Any) -> Any:
        """Until ``script`` returns something truthy; that value."""
        deadline = time.monotonic() + timeout_s
        while True:
            v = self.js(script, *args)
            if v:
                return v
            if time.monotonic() > deadline:
                raise AssertionError("page never satisfied: %s" % script)
            time.sleep(0.1)

    def screenshot(self, path: Path) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(self._call("GET", self._s("/screenshot"))))
        return path

    def close(self) -> None:
        try:
            if self.session:
                self._call("DELETE", self._s(""), timeout=10)
        except (OSError, WebDriverError):
            pass
        self._driver.terminate()
        try:
            self._driver.wait(5)
        except subprocess.TimeoutExpired:
            self._driver.kill()
        shutil.rmtree(self._profile, ignore_errors=True)
