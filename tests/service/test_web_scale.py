"""The web view at 10,000 vehicles: the real page in headless chromium against the real service under
uvicorn, whose stream hub is fed by a synthetic source of 10,000 moving vehicles (their forecasts, a
few alerts) at the live period, as the live loop (or a replica's merged picture) feeds it. The page
shows them, a vehicle selected on the map gets its full detail, zooming in brings the details of the
few vehicles in view, and what a client with the page's view receives stays under 1 MB/s, measured
on the WebSocket by a second plain client and by the page's own count (printed; the figures per fleet
size are in ``trajcast bench stream``)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

from websockets.sync.client import connect

from service.stream.hub import StreamHub
from tests.service.conftest import Running
from tests.service.test_web import attr, coloured_pixels, console_errors, screenshot, wait_for
from trajcast.bench.stream_feed import SyntheticFleet

N_VEHICLES = 10_000
PERIOD_S = 1.0
REFERENCE = (47.397742, 8.545594, 488.0)
MEASURE_S = 10.0
MAX_BYTES_PER_S = 1_000_000
LOAD_S = 90.0  # the first frames of 10,000 vehicles on a loaded 2-core machine: a wait, not what is tested


@contextlib.contextmanager
def synthetic_feed(s: Running, n: int) -> Iterator[SyntheticFleet]:
    """A thread publishing the synthetic fleet's cycle into the service's hub every PERIOD_S, on the
    server's event loop, as the live loop does."""
    hub = s.server.config.app.state.services.stream
    assert isinstance(hub, StreamHub)
    loop = s.server.servers[0].get_loop()
    fleet = SyntheticFleet(n, seed=11)
    stop = threading.Event()
    failures: list[BaseException] = []

    def feed() -> None:
        while not stop.is_set():
            started = time.monotonic()
            try:
                cycle = fleet.cycle(started)
                asyncio.run_coroutine_threadsafe(hub.publish_cycle(cycle, None, REFERENCE), loop).result(timeout=30)
            except BaseException as err:  # the test reports it
                failures.append(err)
                return
            stop.wait(max(0.0, PERIOD_S - (time.monotonic() - started)))

    thread = threading.Thread(target=feed, name="synthetic-feed", daemon=True)
    thread.start()
    try:
        yield fleet
    finally:
        stop.set()
        thread.join(timeout=60)
    assert not failures, failures


def received(driver: Any) -> dict[str, Any]:
    return dict(driver.execute_script("return window.trajcast.received()"))


def plain_client_rate(s: Running, view: str, seconds: float) -> tuple[float, int, int]:
    """A second client with the page's view (given in its query, so that its first frame is of that
    view): its bytes per second after that first (full) frame, the size of that frame, and how many
    frames it measured."""
    sent = json.loads(view)
    query = {"m_per_px": str(sent["m_per_px"])}
    if sent.get("selected"):
        query["selected"] = ",".join(sent["selected"])
    if sent.get("area_enu_m"):
        query["area"] = ",".join(str(c) for c in sent["area_enu_m"])
    with connect(s.base.replace("http://", "ws://") + "/v1/stream?" + urlencode(query), max_size=None, compression=None) as ws:
        while not (text := str(ws.recv(timeout=30))).startswith('{"type":"frame"'):
            pass
        full = len(text.encode())
        total, frames, t0 = 0, 0, time.monotonic()
        while (now := time.monotonic()) - t0 < seconds:
            text = str(ws.recv(timeout=30))
            if text.startswith('{"type":"frame"'):
                total += len(text.encode())
                frames += 1
        return total / (now - t0), full, frames


def test_the_web_view_of_ten_thousand_vehicles(
    serve: Callable[..., Running], browser: Any, tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin

    s = serve(auth=False, api_keys={}, live_period_s=PERIOD_S, reference=REFERENCE)
    with synthetic_feed(s, N_VEHICLES):
        browser.get(f"{s.base}/")
        wait_for(browser, lambda d: received(d)["vehicles"] == N_VEHICLES, "the page to hold the 10,000 vehicles", timeout_s=LOAD_S)
        wait_for(browser, lambda d: int(attr(d, "#map", "data-drawn") or 0) >= 0.95 * N_VEHICLES, "the map to draw them")
        assert attr(browser, "#map", "data-vehicles") == str(N_VEHICLES)
        assert coloured_pixels(browser, "map") > 5000
        assert int(attr(browser, "#map", "data-alerts") or 0) == 5
        view = wait_for(browser, lambda d: d.execute_script("return window.trajcast.sentView()"), "the page to send its view")
        assert '"m_per_px"' in view and '"area_enu_m":null' in view  # fitting the view to all: no area

        # bytes per second: the page's own count, and a second client with the same view
        before, t0 = received(browser), time.monotonic()
        rate, full, frames = plain_client_rate(s, view, MEASURE_S)
        after, t1 = received(browser), time.monotonic()
        page_rate = (after["bytes"] - before["bytes"]) / (t1 - t0)
        print(
            f"10,000 vehicles, zoomed out: {rate / 1e3:.0f} KB/s on a second client ({frames} frames, full frame {full / 1e3:.0f} KB), "
            f"{page_rate / 1e3:.0f} KB/s counted by the page"
        )
        record_property("stream bytes/s (second client)", round(rate))
        record_property("stream bytes/s (the page)", round(page_rate))
        assert frames >= MEASURE_S / PERIOD_S / 2, frames  # it was fed
        assert rate < MAX_BYTES_PER_S and page_rate < MAX_BYTES_PER_S, (rate, page_rate)
        assert after["frames"] > before["frames"]

        # select a vehicle on the map: it gets its full detail and its altitude chart
        canvas = browser.find_element("id", "map")
        size = canvas.size
        for attempt in range(3):
            [target] = browser.execute_script("return window.trajcast.idsOnScreen(1)")
            x, y = browser.execute_script("return window.trajcast.screenOf(arguments[0])", target)
            ActionChains(browser).move_to_element_with_offset(canvas, int(x - size["width"] / 2), int(y - size["height"] / 2)).click().perform()
            try:
                wait_for(browser, lambda d: d.find_element("id", "selected").text != "none", "a vehicle selected from the map", timeout_s=5.0)
                break
            except AssertionError:
                if attempt == 2:
                    raise
        chosen = browser.find_element("id", "selected").text
        wait_for(
            browser,
            lambda d: attr(d, "#altitude", "data-vehicle-id") == chosen and int(attr(d, "#altitude", "data-points") or 0) > 60,
            "the chosen one's detail",
        )
        wait_for(
            browser,
            lambda d: [e.get_attribute("data-vehicle-id") for e in d.find_elements("css selector", "#vehicles li")] == [chosen],
            "the chosen one listed",
        )
        assert "zoom in" in browser.find_element("id", "no-vehicles").text
        screenshot(browser, tmp_path, "web-view-10k.png", record_property)

        # zoom in about the chosen one: the page asks for its area, and gets the details of the few there
        x, y = browser.execute_script("return window.trajcast.screenOf(arguments[0])", chosen)
        origin = ScrollOrigin.from_element(canvas, int(x - size["width"] / 2), int(y - size["height"] / 2))
        for _ in range(6):  # about 90 times closer
            ActionChains(browser).scroll_from_origin(origin, 0, -500).perform()
        wait_for(browser, lambda d: '"area_enu_m":[' in d.execute_script("return window.trajcast.sentView()"), "the page to send its area")
        zoomed = wait_for(
            browser, lambda d: (r := received(d))["vehicles"] < N_VEHICLES / 10 and r["detailed"] > 1 and r, "the details of the vehicles in view"
        )
        assert zoomed["detailed"] == zoomed["vehicles"]
        wait_for(browser, lambda d: len(d.find_elements("css selector", "#vehicles li")) == zoomed["vehicles"], "the vehicles in view listed")
        screenshot(browser, tmp_path, "web-view-10k-zoomed.png", record_property)
        assert console_errors(browser) == []
