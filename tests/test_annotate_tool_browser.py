"""``homer annotate`` in a real browser: headless Chromium opens the served page, which connects and
shows the GUI; pressing its buttons changes the session and saves an annotation version.

``HOMER_UPDATE_DOCS_IMAGES=1`` also writes the page's screenshot to docs/images/annotate_page.png.
"""

from __future__ import annotations

import io
import os
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from homer.clients.annotate.gui import serve
from homer.clients.annotate.session import AnnotationSession
from homer.clients.sim.collect import CollectConfig, collect
from PIL import Image
from selenium import webdriver
from selenium.webdriver.common.by import By

from homer.cli import main
from homer_policy.data.store import open_dataset

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "images" / "annotate_page.png"

pytestmark = pytest.mark.skipif(
    not (CHROMIUM.exists() and CHROMEDRIVER.exists()),
    reason=f"the browser test needs Chromium at {CHROMIUM} and chromedriver at {CHROMEDRIVER}",
)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_for(condition: Callable[[], bool], timeout_s: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.2)
    return False


@pytest.fixture
def demos(tmp_path) -> Path:
    path = tmp_path / "cube"
    assert collect(CollectConfig(task="cube", out=path, episodes=1, image_size=32, num_points=256)) == 0
    return path


@pytest.fixture
def browser() -> Iterator[object]:
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for argument in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--window-size=1000,700",
    ):
        options.add_argument(argument)
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(executable_path=str(CHROMEDRIVER)))
    try:
        yield driver
    finally:
        driver.quit()


def save_screenshot(png: bytes, path: Path) -> None:
    """The screenshot as an optimised RGB PNG (a few tens of kB: the page is mostly flat colour)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    image = Image.open(io.BytesIO(png)).convert("RGB")
    image.save(path, optimize=True)


def test_the_page_connects_shows_the_gui_and_its_buttons_act_on_the_session(demos, browser, tmp_path) -> None:
    session = AnnotationSession(demos)
    port = free_port()
    server = serve(session, "127.0.0.1", port)
    try:
        browser.get(f"http://127.0.0.1:{port}")

        def page() -> str:
            return browser.find_element(By.TAG_NAME, "body").text

        assert wait_for(lambda: "1 of 1 episodes left, 1 of 1 keyposes left" in page()), page()[:500]
        assert "Connected" in page() and "Episode 1/1" in page() and "ep_000000" in page()

        def press(label: str) -> None:
            buttons = [b for b in browser.find_elements(By.TAG_NAME, "button") if b.text.strip() == label]
            assert buttons, f"no button {label!r} on the page"
            browser.execute_script("arguments[0].scrollIntoView(); arguments[0].click();", buttons[0])

        press("Accept the points shown")  # the scripted demonstration's salient point is right
        assert wait_for(lambda: session.progress().keyposes_left == 0)
        assert wait_for(lambda: "1 of 1 episodes left, 0 of 1 keyposes left" in page()), page()[:500]
        press("Save episode")
        assert wait_for(lambda: open_dataset(demos).episode(0).annotation_version == 1)
        assert open_dataset(demos).episode(0).annotation_attrs()["done"] == [True]
        assert wait_for(lambda: "0 of 1 episodes left" in page()), page()[:500]
        status = browser.find_element(By.XPATH, "//p[contains(., 'episodes left')]")
        browser.execute_script("arguments[0].scrollIntoView();", status)
        png = browser.get_screenshot_as_png()
        shot = SCREENSHOT if os.environ.get("HOMER_UPDATE_DOCS_IMAGES") == "1" else tmp_path / "annotate_page.png"
        save_screenshot(png, shot)
        assert np.asarray(Image.open(shot)).std() > 0  # not a blank page
    finally:
        server.stop()


def test_the_command_names_its_flags_and_refuses_a_missing_dataset(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit):
        main(["annotate", "--help"])
    help_text = capsys.readouterr().out
    assert "DATASET" in help_text and "--port" in help_text and "--host" in help_text and "127.0.0.1" in help_text
    assert main(["annotate", str(tmp_path / "none")]) == 2
    assert "no dataset at" in capsys.readouterr().err
