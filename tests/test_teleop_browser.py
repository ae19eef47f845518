"""The teleop page in headless Chromium against the real server and simulator: the keyboard's
messages (the page's own path; WebXR cannot run headless) move the end effector, Start/End record
an episode, the RTT display updates. ``HOMER_UPDATE_DOCS_IMAGES=1`` also writes the page's screenshot
to docs/images/teleop_page.png."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
from homer.clients.teleop.app import TeleopApp
from homer.clients.teleop.config import TeleopConfig
from homer_client.vocabulary import ObsKey
from selenium import webdriver
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import WebDriverWait

from homer_policy.data.store import open_dataset

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "images" / "teleop_page.png"

pytestmark = pytest.mark.skipif(
    not (CHROMIUM.exists() and CHROMEDRIVER.exists()),
    reason="needs Debian's chromium and chromedriver at /usr/bin (apt-get install chromium chromium-driver)",
)


@pytest.fixture
def browser():
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for argument in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=900,560"):
        options.add_argument(argument)
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(executable_path=str(CHROMEDRIVER)))
    try:
        yield driver
    finally:
        driver.quit()


def test_the_keyboard_and_the_mouse_drive_the_simulator_and_an_episode_is_recorded(tmp_path: Path, browser) -> None:
    config = TeleopConfig(task="cube", out=tmp_path / "demos", port=0, image_size=64, num_points=128)
    with TeleopApp(config) as app:
        browser.get(app.urls()[0])
        wait = WebDriverWait(browser, 15)
        wait.until(lambda d: d.find_element(By.ID, "status").text == "connected")
        wait.until(lambda d: d.find_element(By.ID, "rtt").text.endswith("ms"))  # idle messages are echoed too
        start = np.asarray(app.session.observation[ObsKey.EE_POSE_WORLD][:3]).copy()

        browser.find_element(By.ID, "start").click()
        wait.until(lambda d: d.find_element(By.ID, "recording").text.startswith("recording cube"))
        page = browser.find_element(By.TAG_NAME, "body")
        ActionChains(browser).key_down("w", page).pause(0.6).key_up("w", page).perform()  # 0.2 m/s forward
        ActionChains(browser).key_down("r", page).pause(0.4).key_up("r", page).perform()  # then up
        pad = browser.find_element(By.ID, "pad")  # then 5 cm to the left, dragging the mouse 50 px
        drag = ActionChains(browser).click_and_hold(pad).pause(0.2).move_by_offset(-25, 0).pause(0.2)
        drag.move_by_offset(-25, 0).pause(0.3).release().perform()
        time.sleep(1.2)
        browser.find_element(By.ID, "end").click()
        wait.until(lambda _: app.session.counts.episodes_recorded == 1)

        moved = np.asarray(app.session.observation[ObsKey.EE_POSE_WORLD][:3]) - start
        stats = browser.execute_script("return window.homerTeleop.stats()")
        commanded = np.asarray(stats["keyboardPosition"])  # the keys' and the mouse's motion, robot axes
        assert commanded[0] > 0.06 and commanded[2] > 0.04 and commanded[1] == pytest.approx(0.05, abs=1e-6)
        np.testing.assert_allclose(moved, commanded, atol=0.025)
        assert stats["echoes"] > 10 and stats["sent"] >= stats["echoes"]
        assert browser.find_element(By.ID, "rtt").text.count("/") == 3
        wait.until(lambda d: "episodes saved: 1" in d.find_element(By.ID, "recording").text)
        shot = SCREENSHOT if os.environ.get("HOMER_UPDATE_DOCS_IMAGES") == "1" else tmp_path / "teleop_page.png"
        assert browser.save_screenshot(str(shot)) and shot.stat().st_size > 0

    dataset = open_dataset(config.out)
    assert len(dataset) == 1
    episode = dataset.episode(0)
    assert episode.attrs["source"] == "teleop" and episode.num_steps == app.session.counts.recorded_steps
    targets = np.asarray(episode["action/ee_target_world"][:])
    assert targets[-1, 0] - targets[0, 0] > 0.06  # the recorded targets went forward
