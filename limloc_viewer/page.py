"""The viewer page driven from Playwright: one set of probes for the browser tests, the page
benchmark and the screenshot script.

Nothing here imports Playwright; functions take its ``Browser`` / ``Page`` objects.
"""

from __future__ import annotations

import re
import time
from urllib.parse import urlparse

CHROMIUM = "/usr/bin/chromium"
# Debian's chromium, headless: software WebGL (SwiftShader), nothing that calls home.
CHROMIUM_ARGS = ("--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run")
LOOPBACK = ("127.0.0.1", "localhost")
LOAD_S = 60  # first contact: the client bundle and the scene over websocket, software WebGL


def block_non_loopback(route) -> None:
    """A Playwright route handler: only loopback requests leave the browser."""
    if (urlparse(route.request.url).hostname or "") in LOOPBACK:
        route.continue_()
    else:
        route.abort()


def open_page(browser, url: str, width: int = 1400, height: int = 1000, timeout_s: float = LOAD_S):
    """A new page (in its own context) on the viewer at ``url``, once its controls are drawn."""
    ctx = browser.new_context(viewport={"width": width, "height": height})
    page = ctx.new_page()
    page.route("**/*", block_non_loopback)
    page.goto(url)
    page.get_by_text("HPR exponent", exact=True).wait_for(timeout=timeout_s * 1000)
    return page


def wait_until(pred, timeout: float, what: str | None = None, poll: float = 0.1):
    """pred()'s first truthy value; on timeout, AssertionError naming ``what`` (None: return None)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(poll)
    if what is None:
        return None
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def li_number(page, prefix: str) -> int | None:
    """The integer of the page's list item "PREFIX: N" (None when there is none)."""
    for t in page.locator("li", has_text=prefix).all_inner_texts():
        m = re.match(rf"\W*{re.escape(prefix)}:\s*([\d,]+)", t)
        if m:
            return int(m.group(1).replace(",", ""))
    return None


def page_counters(page) -> dict[str, int | None]:
    """The integer counters and fate counts the page shows for the selected reference."""
    from limloc.fates import FATES

    out = {k: li_number(page, k) for k in ("keypoints", "lifted", "frustum points", "visible points")}
    out.update({f.key: li_number(page, f"fate {f.key}") for f in FATES})
    return out


def stats_counters(entry: dict) -> dict[str, int]:
    """The same counters from a stats.json image entry."""
    return {"keypoints": entry["keypoints"], "lifted": entry["lifted"], "frustum points": entry["frustum_points"],
            "visible points": entry["visible_points"], **entry["fates"]}


def _control(page, label: str, inner: str):
    return page.locator(
        f"xpath=//label[normalize-space()='{label}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]{inner}")


def number_input(page, label: str):
    """The number box beside a slider/number control with this label."""
    return _control(page, label, "//input[contains(@class,'mantine-NumberInput-input')]")


def type_value(page, label: str, value) -> None:
    """Type a value into a slider's number box, as a user does."""
    box = number_input(page, label)
    box.fill(str(value))
    box.press("Enter")


def choose(page, label: str, option: str) -> None:
    """Pick an option of a dropdown control the way a user does: open it, click the option."""
    box = _control(page, label, "//input").first
    box.scroll_into_view_if_needed()
    box.click(timeout=120_000)  # a busy software-WebGL page is slow to settle
    page.get_by_role("option", name=option, exact=True).click(timeout=120_000)


class LoopbackClient:
    """A viser client without a browser: the websocket a page opens, read on a thread, counting
    what the server sends it (a session per connection, as a browser gets). ``received`` and
    ``last_at`` tell whether redraws keep arriving; close() disconnects."""

    def __init__(self, url: str, timeout_s: float = LOAD_S):
        import threading

        import viser
        from websockets.sync.client import connect

        ws_url = url.replace("http://", "ws://", 1)
        self._ws = connect(ws_url, subprotocols=[f"viser-v{viser.__version__}"], open_timeout=timeout_s,
                           max_size=None)
        # viser counts a client as connected once it reports its camera, as a page does first.
        self.send_camera()
        self.received = 0
        self.bytes = 0
        self.last_at = 0.0
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            for message in self._ws:
                with self._lock:
                    self.received += 1
                    self.bytes += len(message)
                    self.last_at = time.monotonic()
        except ConnectionClosed:
            pass

    def send_camera(self, position=(0.0, 0.0, -3.0), look_at=(0.0, 0.0, 0.0)) -> None:
        import msgspec
        from viser._messages import ViewerCameraMessage

        msg = ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=tuple(position), fov=1.0, near=0.01, far=100.0,
                                  image_height=720, image_width=1280, look_at=tuple(look_at),
                                  up_direction=(0.0, -1.0, 0.0))
        self._ws.send(msgspec.msgpack.encode(msg.as_serializable_dict()))

    def count(self) -> int:
        with self._lock:
            return self.received

    def close(self) -> None:
        self._ws.close()
        self._thread.join(10)
