"""Open a local HTML page in headless Chromium (selenium + chromium-driver) and screenshot it.

Skips (pytest.skip, with the reason) when selenium, chromium or chromedriver is absent:
`apt-get install chromium chromium-driver` and `pip install selenium` enable it. WebGL
runs on SwiftShader (software), so no GPU or display is needed.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = ("chromium", "chromium-browser", "google-chrome")


def _binary() -> str | None:
    return next((p for p in map(shutil.which, CHROMIUM) if p), None)


def load_page(path: Path, wait_for: str, timeout_s: float = 60.0) -> dict:
    """Open ``path``; wait until ``document.body.dataset.viewer`` is not ``pending``.

    -> {"state": that value, "errors": window.reportErrors + SEVERE console entries,
        "screenshot": uint8 RGB [H, W, 3], "rect": the element ``wait_for``'s box (CSS px)}.
    """
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium not installed")
    binary, driver_bin = _binary(), shutil.which("chromedriver")
    if binary is None or driver_bin is None:
        pytest.skip("chromium / chromedriver not installed (apt-get install chromium "
                    "chromium-driver)")  # fmt: skip
    from PIL import Image
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = binary
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--window-size=1000,800", "--allow-file-access-from-files"):  # fmt: skip
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=opts, service=Service(driver_bin))
    try:
        driver.get(Path(path).resolve().as_uri())
        end = time.monotonic() + timeout_s
        state = "pending"
        while time.monotonic() < end:
            state = driver.execute_script("return document.body.dataset.viewer")
            if state != "pending":
                break
            time.sleep(0.25)
        time.sleep(1.0)  # a few frames after the load event
        errors = list(driver.execute_script("return window.reportErrors || []"))
        errors += [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        rect = driver.execute_script(
            f"const r = document.querySelector('{wait_for}').getBoundingClientRect();"
            "return [r.left, r.top, r.width, r.height, window.devicePixelRatio];"
        )
        png = driver.get_screenshot_as_png()
    finally:
        driver.quit()
    import io

    shot = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    return {"state": state, "errors": errors, "screenshot": shot, "rect": rect}
