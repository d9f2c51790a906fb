"""Take the screenshots of docs/console.md: the console in headless Chromium on the emulated Motta cell.

    .venv/bin/python docs/gen_console_screenshots.py [OUT_DIR]     (default docs/img)

Runs a daemon on the ABB S3 + ROMER emulators and the console in-process (tests/console_support.py),
drives the pages as an operator and a viewer, and writes console-*.png. About a minute and a half.
"""

from __future__ import annotations

import base64
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from calsvc import robots  # noqa: E402
from tests.console_support import sign_in, site, start_browser  # noqa: E402


def shot(driver: Any, path: Path, height: int | None = None) -> None:
    """The whole page (beyond the window), as PNG."""
    time.sleep(0.4)  # let the last live update paint
    metrics = driver.execute_cdp_cmd("Page.getLayoutMetrics", {})
    full = height or int(metrics["cssContentSize"]["height"])
    data = driver.execute_cdp_cmd("Page.captureScreenshot", {
        "format": "png", "captureBeyondViewport": True,
        "clip": {"x": 0, "y": 0, "width": 1280, "height": min(full, 2600), "scale": 1}})
    path.write_bytes(base64.b64decode(data["data"]))
    print(path)


def pose_file(path: Path) -> Path:
    """16 calibration poses inside the IRB2000's limits, and two beyond them (skipped, with the reason)."""
    chain = robots.load("irb2000")
    lo = np.array([j.lower for j in chain.joints])
    hi = np.array([j.upper for j in chain.joints])
    rng = np.random.default_rng(7)
    rows = [rng.uniform(lo * 0.6, hi * 0.6) for _ in range(16)]
    rows.insert(5, hi + 0.3)
    rows.insert(11, lo - 0.2)
    lines = ["q1,q2,q3,q4,q5,q6,set"] + [",".join(f"{v:.5f}" for v in q) + ",calibration" for q in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def until(driver: Any, condition: Any, timeout: float = 60.0) -> Any:
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout, poll_frequency=0.1).until(condition)


def main() -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    out = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO / "docs" / "img"
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, site(Path(tmp)) as s:
        driver = start_browser(Path(tmp) / "profile")
        try:
            driver.set_window_size(1280, 1000)
            driver.get(s.url + "/login")
            shot(driver, out / "console-signin.png", 520)
            sign_in(driver, s.url, "olga")
            until(driver, lambda d: d.find_elements(By.CSS_SELECTOR, "#cells article"))
            shot(driver, out / "console-cells.png", 560)

            # A pose-file campaign with two poses beyond the joint limits: skipped, with the reason.
            driver.get(s.url + "/cells/motta")
            until(driver, lambda d: d.find_elements(By.ID, "start-form"))
            Select(driver.find_element(By.ID, "plan")).select_by_value("file")
            driver.find_element(By.ID, "poses").send_keys(str(pose_file(Path(tmp) / "cube-poses.csv")))
            validation = driver.find_element(By.NAME, "validation")
            validation.clear()
            validation.send_keys("8")
            driver.find_element(By.NAME, "name").send_keys("acceptance after gearbox change")
            driver.find_element(By.ID, "start").click()
            until(driver, lambda d: d.find_element(By.ID, "status").get_attribute("data-status") == "done")
            shot(driver, out / "console-campaign-done.png")
            driver.find_element(By.LINK_TEXT, "Results and report →").click()
            until(driver, lambda d: d.find_elements(By.ID, "report"))
            driver.switch_to.frame(driver.find_element(By.ID, "report"))
            until(driver, lambda d: d.find_elements(By.TAG_NAME, "h1"))
            driver.switch_to.default_content()
            shot(driver, out / "console-results.png", 1500)

            # A long campaign, live, then the e-stop.
            driver.get(s.url + "/cells/motta")
            until(driver, lambda d: d.find_elements(By.ID, "start-form"))
            driver.find_element(By.NAME, "seed").clear()
            driver.find_element(By.NAME, "seed").send_keys("3")
            driver.find_element(By.ID, "start").click()
            until(driver, lambda d: int(d.find_element(By.ID, "progress-text").get_attribute("data-done") or 0) >= 45)
            shot(driver, out / "console-campaign-live.png")
            driver.find_element(By.ID, "estop").click()
            until(driver, lambda d: d.find_element(By.ID, "status").get_attribute("data-status") == "paused")
            shot(driver, out / "console-estop.png", 700)
            driver.get(s.url + "/cells/motta")
            until(driver, lambda d: len(d.find_elements(By.CSS_SELECTOR, "#campaigns tr[data-campaign]")) == 2)
            shot(driver, out / "console-campaigns.png")
            cid = driver.find_element(By.CSS_SELECTOR, "#campaigns tr[data-campaign]").get_attribute("data-campaign")
            driver.delete_all_cookies()
            sign_in(driver, s.url, "victor")
            until(driver, lambda d: d.find_elements(By.CSS_SELECTOR, "#cells article"))
            driver.get(f"{s.url}/cells/motta/campaigns/{cid}")
            until(driver, lambda d: d.find_element(By.ID, "status").get_attribute("data-status") == "paused")
            shot(driver, out / "console-viewer.png", 700)
        finally:
            driver.quit()
    # A protective stop at the 4th move that is not cleared: the campaign pauses, the fault is listed.
    with tempfile.TemporaryDirectory() as tmp, site(Path(tmp), "robot.protective_stop=pose:4,"
                                                     "robot.protective_hold=600") as s:
        driver = start_browser(Path(tmp) / "profile")
        try:
            driver.set_window_size(1280, 1000)
            sign_in(driver, s.url, "olga")
            driver.get(s.url + "/cells/motta")
            until(driver, lambda d: d.find_elements(By.ID, "start-form"))
            driver.find_element(By.ID, "start").click()
            until(driver, lambda d: d.find_elements(By.CSS_SELECTOR, "#faults li.fault"))
            shot(driver, out / "console-fault.png")
        finally:
            driver.quit()


if __name__ == "__main__":
    main()
