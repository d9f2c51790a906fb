"""The console in headless Chromium (Selenium) against a daemon on the ABB S3 + ROMER emulators.

An operator signs in, runs a short campaign to its results and report, starts another, watches its
progress advance live and presses the e-stop: the emulated robot starts no move after it. A viewer
finds no controls, and a control POST forged with the viewer's own cookie and CSRF token gets 403.
No page asks for anything outside the console's origin.

CI installs Debian's ``chromium`` and ``chromium-driver`` (make system-deps); there a missing
browser fails the test, elsewhere it skips with the reason.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("starlette")
from tests.console_support import Site, chromium_paths, sign_in, site, start_browser  # noqa: E402

RUN = 20.0  # seconds: a campaign step on the emulators takes well under a second per pose


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    chromium_paths()
    with site(tmp_path_factory.mktemp("console")) as s:
        yield s


@pytest.fixture()
def driver(tmp_path: Path) -> Iterator[Any]:
    d = start_browser(tmp_path / "profile")
    d.set_page_load_timeout(30)
    try:
        yield d
    finally:
        d.quit()


def wait(driver: Any, condition: Any, timeout: float = RUN, what: str = "") -> Any:
    from selenium.common.exceptions import StaleElementReferenceException
    from selenium.webdriver.support.ui import WebDriverWait

    # Live parts of a page are redrawn on every update: an element found a moment ago may be gone.
    return WebDriverWait(driver, timeout, poll_frequency=0.05,
                         ignored_exceptions=[StaleElementReferenceException]).until(condition, what)


def live_read(read: Any) -> Any:
    """``read()``, again if the element it found was redrawn before it was read (a live update between
    find_element and .text: StaleElementReferenceException, seen under load)."""
    from selenium.common.exceptions import StaleElementReferenceException

    for _ in range(50):
        try:
            return read()
        except StaleElementReferenceException:
            time.sleep(0.02)
    return read()


def text_of(driver: Any, element_id: str) -> str:
    from selenium.webdriver.common.by import By

    return str(live_read(lambda: driver.find_element(By.ID, element_id).text))


def attribute_of(driver: Any, element_id: str, name: str) -> str:
    from selenium.webdriver.common.by import By

    value = live_read(lambda: driver.find_element(By.ID, element_id).get_attribute(name))
    return "" if value is None else str(value)  # not set yet: empty, as the callers' `or 0` expects


def foreign_requests(driver: Any, origin: str) -> list[str]:
    """URLs the browser asked for (network log and the page's resource timing) that are not the console's.

    chrome:// URLs are the browser's own first tab, served from inside the browser (no network)."""
    urls = []
    for entry in driver.get_log("performance"):
        msg = json.loads(entry["message"])["message"]
        if msg.get("method") == "Network.requestWillBeSent":
            urls += [msg["params"]["request"]["url"], msg["params"].get("documentURL", "about:blank")]
    urls += driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    assert urls, "the performance log recorded no request at all"
    return [u for u in urls if not (u.startswith((origin + "/", "data:", "chrome://")) or u == "about:blank")]


def test_operator_runs_a_campaign_sees_it_live_and_the_estop_stops_the_robot(live: Site, driver: Any) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    seen: list[str] = []
    sign_in(driver, live.url, "olga")
    wait(driver, lambda d: d.find_elements(By.CSS_SELECTOR, "#cell-motta table.devices"), what="the cell and its devices")
    card = driver.execute_script("return document.getElementById('cell-motta').innerText")  # redrawn live: no handle
    assert "robot" in card and "romer" in card and "abb-s3" in card and "idle" in card
    seen += foreign_requests(driver, live.url)

    # A short campaign to its end: the results page, the report and the downloads.
    driver.find_element(By.LINK_TEXT, "motta").click()
    wait(driver, lambda d: d.find_elements(By.ID, "start-form"), what="the start form")
    Select(driver.find_element(By.ID, "plan")).select_by_value("random")
    for name, value in (("count", "12"), ("validation", "6"), ("seed", "4"), ("verify", "4")):
        field = driver.find_element(By.NAME, name)
        field.clear()
        field.send_keys(value)
    driver.find_element(By.ID, "start").click()
    wait(driver, lambda d: "/campaigns/motta-" in d.current_url, what="the live page")
    wait(driver, lambda d: d.find_element(By.ID, "status").get_attribute("data-status") == "done", timeout=60,
         what="the short campaign to finish")
    # 12 calibration + 6 validation poses, then 4 verification targets moved to twice (nominal, compensated)
    assert text_of(driver, "progress-text") == "26/26"
    assert int(attribute_of(driver, "chart", "data-points")) >= 8
    assert "validation" in text_of(driver, "errors") and "after" in text_of(driver, "errors")
    seen += foreign_requests(driver, live.url)
    driver.find_element(By.LINK_TEXT, "Results and report →").click()
    wait(driver, lambda d: d.find_elements(By.ID, "downloads"), what="the results page")
    links = [a.get_attribute("href") for a in driver.find_elements(By.CSS_SELECTOR, "#downloads a")]
    assert [u.rsplit("/", 1)[1] for u in links] == ["cell.urdf", "robot.urdf", "errors.csv", "report.json",
                                                    "verification.json"]
    driver.switch_to.frame(driver.find_element(By.ID, "report"))
    wait(driver, lambda d: "Calibration report" in d.find_element(By.TAG_NAME, "h1").text, timeout=60,
         what="the report in its frame")
    headings = [h.text for h in driver.find_elements(By.TAG_NAME, "h2")]
    assert "Accuracy" in headings and "Verification" in headings, headings
    images = driver.execute_script("return Array.from(document.images, i => [i.complete, i.naturalWidth])")
    assert len(images) >= 4 and all(ok and w > 300 for ok, w in images), images
    driver.switch_to.default_content()
    seen += foreign_requests(driver, live.url)
    csv = driver.execute_script("return fetch(arguments[0]).then(r => r.text())", links[2])
    assert csv.splitlines()[0].startswith("set,") or "," in csv.splitlines()[0]
    assert len(csv.splitlines()) > 10

    # A long campaign: progress advances live, then the e-stop.
    driver.get(live.url + "/cells/motta")
    wait(driver, lambda d: d.find_elements(By.ID, "start-form"), what="the start form")
    Select(driver.find_element(By.ID, "plan")).select_by_value("random")
    count = driver.find_element(By.NAME, "count")
    count.clear()
    count.send_keys("400")
    driver.find_element(By.ID, "start").click()
    wait(driver, lambda d: "/campaigns/motta-" in d.current_url, what="the live page")
    cid = driver.current_url.rsplit("/", 1)[1]
    done = lambda d: int(attribute_of(d, "progress-text", "data-done") or 0)  # noqa: E731
    wait(driver, lambda d: done(d) >= 2, what="a first pose")
    first = done(driver)
    wait(driver, lambda d: done(d) >= first + 3, what="progress to advance without a reload")
    assert text_of(driver, "status") == "running"
    driver.find_element(By.ID, "estop").click()
    wait(driver, lambda d: "E-STOP: motta: robot stopped" in text_of(d, "toast"), timeout=10, what="the e-stop reply")
    pressed = time.monotonic()
    wait(driver, lambda d: d.find_element(By.ID, "status").get_attribute("data-status") == "paused", what="paused")
    time.sleep(1.0)  # a robot told to stop must stay stopped
    with live.moves.lock:
        stops = [t for t in live.moves.stops if t <= pressed]
        after = [t for t in live.moves.moves if t > stops[-1]]
    assert stops, "the e-stop never reached the robot"
    assert after == [], f"{len(after)} moves started after the e-stop"
    assert not live.daemon.cells["motta"].world.moving()
    info = live.daemon.cells["motta"].info(live.daemon.cells["motta"].campaign_row(cid))
    assert info.status == "paused" and "emergency stop" in info.reason and info.measured < 400
    seen += foreign_requests(driver, live.url)
    assert seen == [], f"requests outside the console's origin: {seen}"
    # Leave the cell idle for the other test.
    live_read(lambda: driver.find_element(By.ID, "abort").click())
    driver.switch_to.alert.accept()
    wait(driver, lambda d: d.find_element(By.ID, "status").get_attribute("data-status") == "aborted", timeout=40,
         what="aborted")


def test_viewer_sees_no_controls_and_a_forged_control_post_is_refused(live: Site, driver: Any) -> None:
    from selenium.webdriver.common.by import By

    from calsvc.bus import keys
    from calsvc.bus.messages import CampaignAbort, CampaignInfo, CampaignRef, CampaignStart
    from calsvc.bus.rpc import call
    from calsvc.campaign.plans import RandomPlan
    from tests.test_daemon import client, wait_status

    # An operator at a terminal starts a campaign and pauses it: something a viewer could try to resume.
    bus = client(live.endpoint)
    try:
        start = CampaignStart(calibration=[RandomPlan(count=60, seed=8)], validation=[], identify=False)
        cid = call(bus, keys.key("motta", keys.CAMPAIGN_START), start, CampaignInfo, timeout=30).id
        call(bus, keys.key("motta", keys.CAMPAIGN_PAUSE), CampaignRef(campaign=cid), CampaignInfo, timeout=30)
        wait_status(bus, "motta", cid, ("paused",))
        campaigns = len(live.daemon.journal.campaigns("motta"))  # type: ignore[union-attr]

        sign_in(driver, live.url, "victor")
        wait(driver, lambda d: d.find_elements(By.CSS_SELECTOR, "#cells article[data-cell='motta']"), what="the cell")
        assert driver.find_element(By.ID, "estop").is_enabled()  # the e-stop is everyone's
        driver.get(live.url + "/cells/motta")
        wait(driver, lambda d: d.find_elements(By.CSS_SELECTOR, f"#campaigns tr[data-campaign='{cid}']"),
             what="the campaign list")
        assert driver.find_elements(By.ID, "start-form") == [] and driver.find_elements(By.TAG_NAME, "form") != []
        wait(driver, lambda d: "paused" in d.find_element(By.CSS_SELECTOR, f"#campaigns tr[data-campaign='{cid}']").text,
             what="the campaign paused in the list")
        driver.get(f"{live.url}/cells/motta/campaigns/{cid}")
        wait(driver, lambda d: d.find_element(By.ID, "status").get_attribute("data-status") == "paused",
             what="the live page")
        buttons = [b.text.strip() for b in driver.find_elements(By.TAG_NAME, "button")]
        assert buttons == ["Sign out", "E-STOP"], buttons
        for control in ("pause", "resume", "abort", "controls", "start"):
            assert driver.find_elements(By.ID, control) == [], control
        before = -1
        while before != len(live.moves.moves):  # the pose in flight at the pause has finished
            before = len(live.moves.moves)
            time.sleep(0.5)
        paused = wait_status(bus, "motta", cid, ("paused",))
        # The viewer's own session and CSRF token, requests the page never offers: refused by the server.
        reply = driver.execute_script("""
            const csrf = document.querySelector('meta[name=csrf]').content;
            const post = (url, body) => fetch(url, {method: 'POST', headers: {'content-type': 'application/json',
                'x-csrf-token': csrf}, body: JSON.stringify(body)}).then(async r => [r.status, await r.text()]);
            return Promise.all([post('/api/cells/motta/campaigns', {plan: 'random', count: 5}),
                                post(`/api/cells/motta/campaigns/${arguments[0]}/resume`, {}),
                                post(`/api/cells/motta/campaigns/${arguments[0]}/abort`, {})]);""", cid)
        for status, text in reply:
            assert status == 403 and "viewer" in text, (status, text)
        time.sleep(0.5)
        still = wait_status(bus, "motta", cid, ("paused",))
        assert still.measured == paused.measured and len(live.moves.moves) == before
        assert len(live.daemon.journal.campaigns("motta")) == campaigns  # type: ignore[union-attr]
        assert foreign_requests(driver, live.url) == []
        call(bus, keys.key("motta", keys.CAMPAIGN_ABORT), CampaignAbort(campaign=cid), CampaignInfo, timeout=40)
    finally:
        bus.close()


def test_a_protective_stop_shows_as_a_device_fault(tmp_path: Path, driver: Any) -> None:
    """The robot stops itself at its 4th move and stays stopped: the campaign pauses with the reason."""
    from selenium.webdriver.common.by import By

    chromium_paths()
    with site(tmp_path / "faulty", faults="robot.protective_stop=pose:4,robot.protective_hold=120") as s:
        sign_in(driver, s.url, "olga")
        wait(driver, lambda d: d.find_elements(By.CSS_SELECTOR, "#cells article[data-cell='motta']"), what="the cell")
        csrf = driver.find_element(By.CSS_SELECTOR, "meta[name=csrf]").get_attribute("content")
        cid = driver.execute_script("""return fetch('/api/cells/motta/campaigns', {method: 'POST', headers:
            {'content-type': 'application/json', 'x-csrf-token': arguments[0]},
            body: JSON.stringify({plan: 'random', count: 20, validation: 0, identify: false})})
            .then(r => r.json()).then(b => b.id)""", csrf)
        driver.get(f"{s.url}/cells/motta/campaigns/{cid}")
        wait(driver, lambda d: d.find_element(By.ID, "status").get_attribute("data-status") == "paused", timeout=60,
             what="the campaign to pause on the fault")
        faults = wait(driver, lambda d: [li.text for li in d.find_elements(By.CSS_SELECTOR, "#faults li.fault")],
                      what="the fault list")
        assert any("protective stop" in f for f in faults), faults
        assert "protective stop" in text_of(driver, "reason")
        assert int(attribute_of(driver, "progress-text", "data-done")) == 3
