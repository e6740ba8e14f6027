"""Screenshot of the labelling page on real MountainCar queries, taken in headless Chromium.

Publishes one round of two-segment queries rendered from MountainCarContinuous-v0 (held
random actions, so the car swings), serves the page, lets a clip play and saves the page.

Usage::

    python scripts/labelling_screenshot.py --out docs/img/labelling_page.png
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from tensordict import TensorDict

from torchrl_pref import HumanTeacher
from torchrl_pref.envs import make_env
from torchrl_pref.modules.exploration import HeldRandomPolicy


def mountaincar_pairs(n: int, length: int, size: int) -> TensorDict:
    env = make_env("mountaincar", seed=0, size=size)
    skip = 150  # past the start, where the car already swings
    policy = HeldRandomPolicy(env.action_spec_unbatched, repeat=20)
    rollout = env.rollout(skip + 2 * n * length, policy, break_when_any_done=False)
    pixels = rollout["next", "pixels"][skip : skip + 2 * n * length].reshape(
        n, 2, length, *env.observation_spec["pixels"].shape
    )
    env.close()
    return TensorDict({("segments", "pixels"): pixels}, [n])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/img/labelling_page.png"))
    args = parser.parse_args()
    from selenium import webdriver

    root = Path(tempfile.mkdtemp())
    teacher = HumanTeacher(root, port=0)
    teacher.publish(mountaincar_pairs(n=4, length=50, size=84))
    teacher.set_budget(0, 200)
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or shutil.which("chromium-browser")
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-background-networking",
        "--autoplay-policy=no-user-gesture-required",
        "--window-size=1150,900",
    ):
        options.add_argument(arg)
    service = webdriver.ChromeService(shutil.which("chromedriver"))
    browser = webdriver.Chrome(service=service, options=options)
    try:
        browser.get(teacher.url + "?annotator=ada")
        time.sleep(2.5)  # the clip loads and plays a little
        args.out.parent.mkdir(parents=True, exist_ok=True)
        browser.save_screenshot(str(args.out))
    finally:
        browser.quit()
        teacher.close()
        shutil.rmtree(root, ignore_errors=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
