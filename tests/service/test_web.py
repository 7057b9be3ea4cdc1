"""The live web view: the page and its files over plain HTTP, then end to end in a real browser
(Debian's chromium, headless, driven by selenium through Debian's chromedriver: no browser
downloads) against the real service under uvicorn, fed over UDP by the converging fleet."""

from __future__ import annotations

import contextlib
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.conftest import free_udp_port
from tests.service.conftest import FLEET_START_S, READ_KEY, Running, start_converging_fleet

REPO = Path(__file__).resolve().parents[2]
SCREENSHOT_DIR = REPO / "out" / "screenshots"
WAIT_S = 30.0
SKIP_S, LOSS_S = 40.0, 60.1  # the converging pair loses separation at fleet time 60.1 s


# ------------------------------------------------------------------------------------------ plain HTTP


def test_page_and_its_files_are_served_without_credentials(serve: Callable[..., Running]) -> None:
    s = serve()  # auth on: the page itself needs none, the stream does
    page = httpx.get(f"{s.base}/")
    assert page.status_code == 200, page.text
    assert page.headers["content-type"].startswith("text/html")
    for element_id in ("map", "vehicles", "alerts", "status", "altitude", "selected", "latlon"):
        assert f'id="{element_id}"' in page.text, element_id
    assert 'src="static/app.js"' in page.text and "http" not in page.text.split("<body>")[0]  # nothing from elsewhere
    assert "script-src 'self'" in page.headers["content-security-policy"]
    script = httpx.get(f"{s.base}/static/app.js")
    assert script.status_code == 200 and script.headers["content-type"].startswith("text/javascript")
    assert "v1/stream" in script.text
    css = httpx.get(f"{s.base}/static/style.css")
    assert css.status_code == 200 and css.headers["content-type"].startswith("text/css")
    for name in ("index.html", "nothing.js", "..%2Fapp.py", "..%2F..%2Fpyproject.toml"):
        assert httpx.get(f"{s.base}/static/{name}").status_code == 404, name
    paths = httpx.get(f"{s.base}/openapi.json").json()["paths"]
    assert "/" not in paths and not any(p.startswith("/static") for p in paths)


# ---------------------------------------------------------------------------------------------- browser


def wait_for(driver: Any, condition: Callable[[Any], Any], what: str, timeout_s: float = WAIT_S) -> Any:
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    try:
        return WebDriverWait(driver, timeout_s, poll_frequency=0.1).until(condition)
    except TimeoutException:
        status = driver.execute_script("return document.getElementById('status').textContent")
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; status: {status!r}; console: {driver.get_log('browser')}") from None


def attr(driver: Any, css: str, name: str) -> str | None:
    return driver.execute_script("const e = document.querySelector(arguments[0]); return e ? e.getAttribute(arguments[1]) : null", css, name)


def listed_ids(driver: Any) -> list[str]:
    return sorted(e.get_attribute("data-vehicle-id") for e in driver.find_elements("css selector", "#vehicles li"))


def map_view(driver: Any) -> dict[str, Any]:
    return dict(driver.execute_script("return window.trajcast.view()"))


def screenshot(driver: Any, tmp_path: Path, name: str, record_property: Callable[[str, object], None]) -> None:
    """A screenshot for a person to look at: in pytest's tmp_path, and under out/screenshots (gitignored)."""
    shot = tmp_path / name
    assert driver.save_screenshot(str(shot)), f"no screenshot {name}"
    kept = SCREENSHOT_DIR / name
    kept.parent.mkdir(parents=True, exist_ok=True)
    kept.write_bytes(shot.read_bytes())
    record_property(f"screenshot {name}", str(kept))
    print(f"web view screenshot: {shot} and {kept}")


def console_errors(driver: Any) -> list[dict[str, Any]]:
    return [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]


def coloured_pixels(driver: Any, canvas_id: str) -> int:
    """Pixels of a canvas that are neither white nor grey: what the vehicle colours drew."""
    return int(
        driver.execute_script(
            """const c = document.getElementById(arguments[0]);
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let i = 0; i < d.length; i += 4) {
              const r = d[i], g = d[i + 1], b = d[i + 2];
              if (Math.max(r, g, b) - Math.min(r, g, b) > 40) n++;
            }
            return n;""",
            canvas_id,
        )
    )


@pytest.mark.parametrize(
    ("settings", "suffix", "auth"),
    [({"auth": False, "api_keys": {}}, "", "off"), ({}, f"#api_key={READ_KEY}", "api-key")],
    ids=["auth-off", "api-key-in-the-fragment"],
)
def test_page_connects_and_says_how(serve: Callable[..., Running], browser: Any, settings: dict[str, Any], suffix: str, auth: str) -> None:
    """With auth off no credential is needed; with auth on, a key in the URL's fragment (never sent to
    the server in a request line) goes to the stream as its first message."""
    s = serve(**settings)
    browser.get(f"{s.base}/{suffix}")
    wait_for(browser, lambda d: attr(d, "#status", "data-state") == "connected" and attr(d, "#status", "data-seq"), "a snapshot")
    assert attr(browser, "#status", "data-auth") == auth
    assert f"auth {auth}" in browser.find_element("id", "status").text
    assert browser.find_elements("css selector", "#vehicles li") == []
    assert browser.find_element("id", "selected").text == "none"
    assert console_errors(browser) == []


@pytest.mark.parametrize(
    ("settings", "suffix", "phase", "text"),
    [
        ({}, "?api_key=not-a-key-0123456789", "auth-failed", "authentication failed: invalid API key"),
        ({}, "", "auth-failed", "authentication failed: missing credentials"),
        ({"auth": False, "api_keys": {}}, "?area=0,0,10", "refused", "the stream refused this page's URL: area"),
    ],
    ids=["bad-key", "no-credentials", "bad-area"],
)
def test_a_refusal_is_shown_and_not_retried(serve: Callable[..., Running], browser: Any, settings: dict[str, Any], suffix: str, phase: str, text: str) -> None:
    s = serve(**settings)
    browser.get(f"{s.base}/{suffix}")
    wait_for(browser, lambda d: attr(d, "#status", "data-state") == phase, f"the page to show {phase}")
    assert browser.find_element("id", "status").text.startswith(text), browser.find_element("id", "status").text
    time.sleep(1.5)  # longer than the first reconnect back-off: the page must not have retried
    assert attr(browser, "#status", "data-state") == phase


def test_live_view_of_the_converging_pair(serve: Callable[..., Running], browser: Any, tmp_path: Path, record_property: Callable[[str, object], None]) -> None:
    """The page, opened with an API key in its URL before the fleet starts, lists both vehicles as
    they come, shows the converging pair's alert before the loss of separation, selects a vehicle
    from the map and from the list, draws its altitude chart, and logs no console errors."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin

    port = free_udp_port()
    s = serve(mavlink=[f"udpin:127.0.0.1:{port}"], live_period_s=0.5)
    browser.get(f"{s.base}/?api_key={READ_KEY}")
    wait_for(browser, lambda d: attr(d, "#status", "data-state") == "connected", "the stream's hello")
    assert attr(browser, "#status", "data-auth") == "api-key"
    fleet = start_converging_fleet(port, SKIP_S)
    try:
        # when the fleet's clock passed SKIP_S: when the service first has both vehicles (as in test_app)
        deadline = time.monotonic() + FLEET_START_S
        ids: list[str] = []
        while time.monotonic() < deadline and fleet.poll() is None:
            vehicles = httpx.get(f"{s.base}/v1/vehicles", headers=s.headers(READ_KEY)).json()["vehicles"]
            if len(vehicles) == 2 and all(v["position_enu_m"] for v in vehicles):
                ids = [v["id"] for v in sorted(vehicles, key=lambda v: v["sysid"])]
                break
            time.sleep(0.2)
        assert len(ids) == 2, f"the service did not see the fleet's two vehicles (fleet exit code {fleet.poll()})"
        fleet_t0 = time.monotonic() - 0.5
        wait_for(browser, lambda d: listed_ids(d) == sorted(ids), "both vehicles listed")
        pair_css = "#alerts li[data-pair]"
        wait_for(browser, lambda d: d.find_elements("css selector", pair_css), "the converging pair's alert", timeout_s=LOSS_S - SKIP_S + 5.0)
        seen_at = time.monotonic()
        # the alert read in one call: the page rebuilds its alert list at every snapshot, so an
        # element found in one call may be gone by the next (a stale element reference)
        alert = browser.execute_script(
            "const e = document.querySelector(arguments[0]); "
            "return {pair: e.dataset.pair, ttl: e.dataset.timeToLossS, level: e.dataset.level, text: e.innerText}",
            pair_css,
        )
        pair = alert["pair"]
        time_to_loss_s = float(alert["ttl"])
        true_remaining = LOSS_S - SKIP_S - (seen_at - fleet_t0)
        assert true_remaining > 0, "the page showed the alert only after the loss of separation"
        assert pair in (f"{ids[0]}-{ids[1]}", f"{ids[1]}-{ids[0]}"), (pair, ids)
        assert alert["level"] in ("advisory", "caution", "warning")
        assert time_to_loss_s > 0 and f"loss in {time_to_loss_s:.1f} s" in alert["text"], alert["text"]
        # the page shows what the stream said at its last snapshot (up to a period, plus the
        # stream's own period, behind this moment), so its time to loss may run a little long
        assert abs(time_to_loss_s - true_remaining) < 4.0, (time_to_loss_s, true_remaining)
        assert attr(browser, "#map", "data-alerts") == "1" and attr(browser, "#map", "data-vehicles") == "2"

        # select vehicle 2 on the map, then vehicle 1 in the list
        canvas = browser.find_element("id", "map")
        size = canvas.size
        # the pair is converging and the view follows it: where the vehicle was drawn when asked may
        # be a few pixels off by the time the click lands on a loaded machine, so click again, as a
        # user would, up to three times
        for attempt in range(3):
            x, y = browser.execute_script("return window.trajcast.screenOf(arguments[0])", ids[1])
            ActionChains(browser).move_to_element_with_offset(canvas, int(x - size["width"] / 2), int(y - size["height"] / 2)).click().perform()
            try:
                wait_for(browser, lambda d: d.find_element("id", "selected").text == ids[1], "vehicle 2 selected from the map", timeout_s=5.0)
                break
            except AssertionError:
                if attempt == 2:
                    raise
        # the pointer's latitude and longitude come from the service (GET /v1/frame/geodetic), exact
        wait_for(browser, lambda d: "WGS-84" in d.find_element("id", "latlon").text, "the pointer's WGS-84 read-out")
        readout = browser.find_element("id", "latlon")
        assert readout.text.startswith("pointer:") and "flat-earth" not in readout.text, readout.text
        # the fleet flies within a few hundred metres of its reference (47.397742 N, 8.545594 E)
        assert abs(float(readout.get_attribute("data-lat")) - 47.397742) < 0.01, readout.text
        assert abs(float(readout.get_attribute("data-lon")) - 8.545594) < 0.01, readout.text
        # each listed vehicle shows its own position in WGS-84, as the stream gave it
        li = browser.find_element("css selector", f'#vehicles li[data-vehicle-id="{ids[1]}"]')
        assert abs(float(li.get_attribute("data-lat")) - 47.397742) < 0.01 and "°" in li.text, li.text
        browser.find_element("css selector", f'#vehicles li[data-vehicle-id="{ids[0]}"]').click()
        wait_for(browser, lambda d: d.find_element("id", "selected").text == ids[0], "vehicle 1 selected from the list")
        chart = "#altitude"
        wait_for(browser, lambda d: attr(d, chart, "data-vehicle-id") == ids[0] and int(attr(d, chart, "data-points") or 0) > 10, "the altitude chart")
        assert coloured_pixels(browser, "altitude") > 200  # the forecast and its band, in the vehicle's colour
        assert coloured_pixels(browser, "map") > 1000
        assert "selected" in browser.find_element("css selector", f'#vehicles li[data-vehicle-id="{ids[0]}"]').get_attribute("class")

        # a screenshot for a person to look at, once the tracks have some length (still before the loss)
        wait_for(browser, lambda d: float(attr(d, pair_css, "data-time-to-loss-s") or "inf") < 8.0, "the time to loss under 8 s", timeout_s=20.0)
        screenshot(browser, tmp_path, "web-view.png", record_property)

        # a drag pans by what the pointer moved, the wheel zooms about the pointer, "fit view" undoes both
        before = map_view(browser)
        ActionChains(browser).move_to_element_with_offset(canvas, -200, 150).click_and_hold().move_by_offset(120, -60).release().perform()
        panned = map_view(browser)
        assert panned["auto"] is False
        assert panned["cx"] == pytest.approx(before["cx"] - 120 / before["scale"], abs=3 / before["scale"])
        assert panned["cy"] == pytest.approx(before["cy"] - 60 / before["scale"], abs=3 / before["scale"])
        a, b = (browser.execute_script("return window.trajcast.screenOf(arguments[0])", i) for i in ids)
        mid = ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2)
        origin = ScrollOrigin.from_element(canvas, int(mid[0] - size["width"] / 2), int(mid[1] - size["height"] / 2))
        ActionChains(browser).scroll_from_origin(origin, 0, -500).perform()
        zoomed = wait_for(browser, lambda d: (v := map_view(d))["scale"] > 1.5 * panned["scale"] and v, "the wheel to zoom in")
        px, py = int(mid[0]), int(mid[1])  # the world point under the pointer stays there
        for key, offset, sign in (("cx", px - size["width"] / 2, 1), ("cy", py - size["height"] / 2, -1)):
            assert panned[key] + sign * offset / panned["scale"] == pytest.approx(zoomed[key] + sign * offset / zoomed["scale"], abs=3 / panned["scale"])
        screenshot(browser, tmp_path, "web-view-zoomed.png", record_property)
        browser.find_element("id", "fit").click()
        fitted = map_view(browser)
        assert fitted["auto"] is True and fitted["scale"] < zoomed["scale"]
        assert console_errors(browser) == []
    finally:
        fleet.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            fleet.wait(timeout=10)
        if fleet.poll() is None:
            fleet.kill()
            fleet.wait(timeout=10)
