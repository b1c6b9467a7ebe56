"""The labeller in a real browser (Debian's chromium through chromedriver, driven by Selenium), as a technician
uses it: the pre-filled boxes shown, one dragged and one turned with the keys, saved; a box dragged out of the ROI
refused with a message and the file left as it was."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers.env import skip_or_fail
from helpers.labeller import copy_unlabelled, get_json, serving, synth_recording

pytestmark = pytest.mark.slow

try:
    from selenium import webdriver
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.remote.webelement import WebElement
    from selenium.webdriver.support.ui import WebDriverWait
except ImportError:  # the dev extra has it; a clone without it skips here (fails under CI)
    webdriver = None


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    """A generated recording whose frame 1 is not labelled yet (the page opens it first)."""
    copy_unlabelled(synth_recording(tmp_path / "generated"), tmp_path / "rec", frames=(1,))
    return tmp_path / "rec"


@pytest.fixture
def url(recording: Path) -> Iterator[str]:
    with serving(recording) as base:
        yield base


@pytest.fixture
def browser(require_tool: Callable[[str], str], tmp_path: Path) -> Iterator[Any]:
    if webdriver is None:
        skip_or_fail("selenium not installed (pip install -e '.[dev]')")
    options = webdriver.ChromeOptions()
    options.binary_location = require_tool("chromium")
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--no-proxy-server",
                "--window-size=1400,1000", f"--user-data-dir={tmp_path / 'profile'}"):
        options.add_argument(arg)
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(require_tool("chromedriver")))
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


def wait(driver: Any, condition: Callable[[Any], Any], what: str) -> Any:
    return WebDriverWait(driver, 30, poll_frequency=0.1).until(condition, message=f"waiting for {what}")


def polygon(driver: Any, index: int) -> WebElement:
    return driver.find_element(By.CSS_SELECTOR, f'#roi polygon[data-index="{index}"]')


def on_top(driver: Any, count: int) -> int:
    """A box whose centre on screen is its own (no other box drawn over it there): the one a drag picks up."""
    index = driver.execute_script("""
      for (let i = 0; i < arguments[0]; i++) {
        const p = document.querySelector('#roi polygon[data-index="' + i + '"]'), r = p.getBoundingClientRect();
        if (document.elementFromPoint(r.x + r.width / 2, r.y + r.height / 2) === p) return i;
      }
      return -1;""", count)
    assert index >= 0, "every box is covered by another at its centre"
    return int(index)


def saved_objects(recording: Path) -> list[dict[str, Any]]:
    return json.loads((recording / "frames" / "000001.json").read_text())["objects"]


def angle_change(after: float, before: float) -> float:
    """The signed turn from ``before`` to ``after``, head and tail alike: in (−90, 90]."""
    return (after - before + 90.0) % 180.0 - 90.0


def test_drag_and_rotate_change_the_saved_box(browser: Any, url: str, recording: Path) -> None:
    prefill = get_json(url + "api/frames/1")["objects"]
    browser.get(url)
    wait(browser, lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-loaded") == "1", "frame 1")
    shown = browser.find_elements(By.CSS_SELECTOR, "#roi polygon.box")
    assert len(shown) == len(prefill) >= 2  # the model's boxes, drawn
    assert "the model's boxes" in browser.find_element(By.ID, "frame-label").text
    zoom = browser.find_element(By.ID, "roi").rect["width"] / 300  # screen px per ROI px

    k = on_top(browser, len(prefill))
    ActionChains(browser).click_and_hold(polygon(browser, k)).move_by_offset(30, -24).release().perform()
    body = browser.find_element(By.TAG_NAME, "body")
    for _ in range(3):
        body.send_keys("q")  # 1° counter-clockwise each
    ActionChains(browser).key_down(Keys.SHIFT).send_keys("e").key_up(Keys.SHIFT).perform()  # 10° clockwise
    assert "unsaved" in browser.find_element(By.ID, "dirty").text
    browser.find_element(By.ID, "save").click()
    wait(browser, lambda d: "saved" in d.find_element(By.ID, "message").text, "the save")

    saved = saved_objects(recording)
    assert len(saved) == len(prefill)
    before, after = prefill[k]["rbox"], saved[k]["rbox"]
    assert after[0] - before[0] == pytest.approx(30 / zoom, abs=0.5)
    assert after[1] - before[1] == pytest.approx(-24 / zoom, abs=0.5)
    assert after[2:4] == pytest.approx(before[2:4], abs=0.01)
    assert angle_change(after[4], before[4]) == pytest.approx(3 - 10, abs=0.5)
    for j in set(range(len(prefill))) - {k}:
        assert saved[j]["rbox"] == pytest.approx(prefill[j]["rbox"], abs=1e-3)
    assert all(len(o["position_mm"]) == 3 and "yaw_deg" in o for o in saved)
    assert browser.find_element(By.ID, "dirty").text == ""


def test_a_box_dragged_out_of_the_roi_is_refused_with_a_message(browser: Any, url: str, recording: Path) -> None:
    path = recording / "frames" / "000001.json"
    unsaved = path.read_bytes()
    browser.get(url)
    wait(browser, lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-loaded") == "1", "frame 1")
    count = len(browser.find_elements(By.CSS_SELECTOR, "#roi polygon.box"))
    k = on_top(browser, count)
    polygon(browser, k).click()  # selects it
    keys = ActionChains(browser).key_down(Keys.SHIFT)
    for _ in range(31):  # Shift+arrow: 10 ROI px each; 310 px takes any box over the left edge
        keys.send_keys(Keys.ARROW_LEFT)
    keys.key_up(Keys.SHIFT).perform()
    assert "outside" in polygon(browser, k).get_attribute("class")
    browser.find_element(By.ID, "save").click()
    wait(browser, lambda d: "not saved" in d.find_element(By.ID, "message").text, "the refusal")
    message = browser.find_element(By.ID, "message").text
    assert f"objects[{k}].rbox" in message and "reaches outside the 300 x 300 px ROI" in message
    assert path.read_bytes() == unsaved
    assert "unsaved" in browser.find_element(By.ID, "dirty").text


def test_keys_and_handles_edit_add_and_delete_boxes(browser: Any, url: str, recording: Path) -> None:
    prefill = get_json(url + "api/frames/1")["objects"]
    browser.get(url)
    wait(browser, lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-loaded") == "1", "frame 1")
    zoom = browser.find_element(By.ID, "roi").rect["width"] / 300
    keys = ActionChains(browser)
    keys.send_keys(Keys.TAB, "x", *"wwwww").key_down(Keys.SHIFT).send_keys("d").key_up(Keys.SHIFT)  # box 0
    keys.send_keys(Keys.TAB, Keys.DELETE, "n").perform()  # box 1 deleted; a new box in the middle, selected
    ActionChains(browser).click_and_hold(browser.find_element(By.CSS_SELECTOR, "#roi rect.handle.len")) \
        .move_by_offset(round(10 * zoom), 0).release().perform()  # its end 10 px further out: 20 px longer
    ActionChains(browser).click_and_hold(browser.find_element(By.CSS_SELECTOR, "#roi circle.handle.rot")) \
        .move_by_offset(round(-48 * zoom), round(-48 * zoom)).release().perform()  # straight above its centre
    ActionChains(browser).send_keys(Keys.ENTER).perform()
    wait(browser, lambda d: "saved" in d.find_element(By.ID, "message").text, "the save")

    saved = saved_objects(recording)
    assert len(saved) == len(prefill)
    first = prefill[0]["rbox"]
    assert saved[0]["difficult"] is True
    assert saved[0]["rbox"] == pytest.approx([*first[:2], first[2] + 5, first[3] + 10, first[4]], abs=1e-3)
    assert [o["rbox"] for o in saved[1:-1]] == [o["rbox"] for o in prefill[2:]]  # box 1 gone, the others kept
    assert saved[-1]["rbox"] == pytest.approx([149.5, 149.5, 80.0, 16.0, 90.0], abs=1.0)
    assert saved[-1]["class"] == "pen" and "difficult" not in saved[-1] and len(saved[-1]["position_mm"]) == 3
