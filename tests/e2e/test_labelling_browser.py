"""End to end in headless Chromium: the recipe with teacher=human, labelled from the keyboard."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

import pytest

from tests.recipes.test_pebble_aug import REPO, TINY
from torchrl_pref import PreferenceBuffer

CHROMIUM = next(
    (p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None
)
CHROMEDRIVER = shutil.which("chromedriver")

pytestmark = pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="no Chromium and chromedriver (Debian: apt-get install chromium chromium-driver)",
)


def chromium():
    webdriver = pytest.importorskip("selenium.webdriver")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-background-networking",
        "--disable-dev-shm-usage",
        "--autoplay-policy=no-user-gesture-required",
        "--window-size=1200,900",
    ):
        options.add_argument(arg)
    return webdriver.Chrome(service=webdriver.ChromeService(CHROMEDRIVER), options=options)


def wait_for(predicate, timeout=60.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def test_a_person_labels_the_recipe_s_queries_in_chromium(tmp_path):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    run_dir = tmp_path / "run"
    cmd = [
        sys.executable,
        str(REPO / "recipes" / "pebble_aug.py"),
        *TINY,
        "pebble.feedback_per_round=3",
        "pebble.max_feedback=3",
        "teacher=human",
        "teacher.port=0",
        "teacher.timeout_s=300",
        f"run_dir={run_dir}",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    recipe = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    browser = None
    try:
        line = wait_for(lambda: recipe.stdout.readline(), what="the recipe's first line")
        while "labelling page:" not in line:  # a log line: after its time and level
            line = recipe.stdout.readline()
            assert line, "the recipe ended without printing the labelling page's URL"
        url = line.split()[-1]
        browser = chromium()
        assert "?token=" in url  # drawn by default, printed in the URL
        browser.get(url + "&annotator=tester")
        video = browser.find_element(By.ID, "clip")
        keys = [Keys.ARROW_RIGHT, "a", Keys.ARROW_UP]  # right, left, equal
        for i, key in enumerate(keys):
            wait_for(lambda: video.get_attribute("src"), 120, f"query {i} on the page")
            first = wait_for(
                lambda: browser.execute_script(
                    "const v = document.getElementById('clip');"
                    "return v.error ? -1 : (v.readyState >= 2 ? v.currentTime + 1e-6 : 0);"
                ),
                30,
                "the clip to load",
            )
            assert first > 0, "Chromium could not decode the clip"
            time.sleep(0.6)
            later = browser.execute_script("return document.getElementById('clip').currentTime")
            paused = browser.execute_script("return document.getElementById('clip').paused")
            assert not paused and later != first, "the clip does not play"
            if i == 0:
                browser.find_element(By.ID, "speed").send_keys("2")  # playback speed control
                assert browser.execute_script(
                    "return document.getElementById('clip').playbackRate"
                ) in (2, 0.25, 0.5, 1)
                browser.save_screenshot(str(tmp_path / "page.png"))
            src = video.get_attribute("src")
            browser.find_element(By.TAG_NAME, "body").send_keys(key)
            wait_for(
                lambda: "Saved" in browser.find_element(By.ID, "message").text,
                30,
                f"'Saved' after answer {i}",
            )
            if i < len(keys) - 1:
                wait_for(lambda s=src: video.get_attribute("src") != s, 30, "the next query")
        assert recipe.wait(timeout=300) == 0
    finally:
        if browser is not None:
            browser.quit()
        if recipe.poll() is None:
            recipe.kill()
    buffer = PreferenceBuffer(run_dir / "preferences")
    assert len(buffer) == 3
    assert buffer[:]["label"].tolist() == [1.0, 0.0, 0.5]
    assert (tmp_path / "page.png").stat().st_size > 10_000
    exported = (run_dir / "human" / "labels.sqlite").exists()
    assert exported
