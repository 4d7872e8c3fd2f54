"""Headless Debian Chromium for the page tests, with the network cut off (only 127.0.0.1 resolves).

``tests/`` has no ``__init__.py``: tests import this as ``from browser import ...``. :func:`chromium`
finds the browser or says why not (the tests skip with that reason; ``.ci/run`` installs Debian's
``chromium`` and ``chromium-driver`` as root). :func:`dump_dom` runs a page's scripts and returns the
DOM they built; :class:`WebDriver` drives ``chromedriver`` over its W3C HTTP protocol with ``httpx``
(no Selenium needed) for pages that must be clicked and typed into.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from html.parser import HTMLParser
from pathlib import Path

import httpx

#: every host name but the loopback address fails to resolve: the page runs as if the internet were gone
OFFLINE = "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", OFFLINE)


def chromium() -> tuple[str | None, str]:
    """The browser's path, or None and the reason it cannot run here."""
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path, ""
    return None, "no chromium on PATH (Debian: apt-get install chromium chromium-driver; .ci/run does it as root)"


def chromedriver() -> tuple[str | None, str]:
    path = shutil.which("chromedriver")
    return (path, "") if path else (None, "no chromedriver on PATH (Debian: apt-get install chromium-driver)")


def dump_dom(url: str, profile: Path, budget_ms: int = 15000, timeout_s: float = 120.0) -> tuple[str, str]:
    """The page's DOM after its scripts ran (up to ``budget_ms`` of virtual time), and Chromium's log."""
    exe, why = chromium()
    assert exe, why
    done = subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", f"--virtual-time-budget={budget_ms}",
                           "--enable-logging=stderr", "--v=0", "--dump-dom", url],
                          capture_output=True, text=True, timeout=timeout_s, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout, done.stderr


class PageRefs(HTMLParser):
    """Every URL a page references (src, href) and the text of every inline script."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []
        self.inline_scripts: list[str] = []
        self.handlers: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.urls += [attrs[a] for a in ("src", "href") if attrs.get(a)]
        self.handlers += [a for a in attrs if a.startswith("on")]
        if tag == "script":
            self._in_script = "src" not in attrs
            if self._in_script:
                self.inline_scripts.append("")

    def handle_endtag(self, tag):
        if tag == "script":
            self._in_script = False

    def handle_data(self, data):
        if self._in_script:
            self.inline_scripts[-1] += data


def policy(header: str) -> dict[str, list[str]]:
    """A Content-Security-Policy header as {directive: [values]}."""
    out = {}
    for part in header.split(";"):
        name, *values = part.split()
        out[name] = values
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class WebDriver:
    """A minimal W3C WebDriver client for ``chromedriver`` (one session, headless, offline)."""

    def __init__(self, profile: Path, timeout_s: float = 60.0, size: tuple[int, int] = (1280, 900)) -> None:
        exe, why = chromium()
        driver, why_driver = chromedriver()
        assert exe and driver, why or why_driver
        port = _free_port()
        self._proc = subprocess.Popen([driver, f"--port={port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self._http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=timeout_s)
        deadline = time.monotonic() + timeout_s
        while True:  # ready when /status says so
            try:
                if self._http.get("/status").json()["value"]["ready"]:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or self._proc.poll() is not None:
                self._proc.kill()
                raise RuntimeError("chromedriver did not start")
            time.sleep(0.05)
        args = [*FLAGS, f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}"]
        caps = {"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": {
            "binary": exe, "args": args}, "goog:loggingPrefs": {"browser": "ALL"}}}}
        try:
            self.session = self._call("POST", "/session", caps)["sessionId"]
        except Exception:
            self.close()
            raise

    def _call(self, method: str, path: str, body: dict | None = None):
        r = self._http.request(method, path, json=body)
        value = r.json()["value"]
        if r.status_code >= 400:
            raise RuntimeError(f"webdriver {method} {path}: {value.get('error')}: {value.get('message', '')[:300]}")
        return value

    def _s(self, method: str, path: str, body: dict | None = None):
        return self._call(method, f"/session/{self.session}{path}", body)

    def get(self, url: str) -> None:
        self._s("POST", "/url", {"url": url})

    def js(self, script: str, *args):
        """Run ``script`` (a function body; ``arguments[i]`` are ``args``) in the page; its return value."""
        return self._s("POST", "/execute/sync", {"script": script, "args": list(args)})

    def find(self, css: str) -> str:
        found = self._s("POST", "/element", {"using": "css selector", "value": css})
        return next(iter(found.values()))

    def click(self, css: str) -> None:
        self._s("POST", f"/element/{self.find(css)}/click", {})

    def type(self, css: str, text: str) -> None:
        element = self.find(css)
        self._s("POST", f"/element/{element}/clear", {})
        self._s("POST", f"/element/{element}/value", {"text": text})

    def wait(self, script: str, timeout_s: float = 20.0, *args):
        """Poll ``script`` until it returns something truthy; that value (or AssertionError on timeout)."""
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.js(script, *args)
            if value:
                return value
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for: {script}")
            time.sleep(0.05)

    def screenshot(self, path: Path) -> None:
        import base64

        path.write_bytes(base64.b64decode(self._s("GET", "/screenshot")))

    def close(self) -> None:
        try:
            if getattr(self, "session", None):
                self._s("DELETE", "")
        except (httpx.HTTPError, RuntimeError):
            pass
        self._http.close()
        self._proc.terminate()
        try:
            self._proc.wait(10)
        except subprocess.TimeoutExpired:
            self._proc.kill()

    def __enter__(self) -> WebDriver:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def console_login(wd: WebDriver, url: str, token: str) -> None:
    """Log in to the console at ``url`` with an API token and wait until the page knows the role."""
    wd.get(url + "/")
    wd.wait("return !document.getElementById('login-view').hidden")
    wd.type("#token", token)
    wd.click("#login-button")
    wd.wait("return document.body.dataset.role")


def map_count(wd: WebDriver, what: str) -> int:
    """How many of ``what`` (a data attribute of the console's map: survivors, uavs, debris, ...) it
    draws; -1 before the first draw."""
    return int(wd.js(f"return Number(document.getElementById('map').dataset.{what} || -1)"))
