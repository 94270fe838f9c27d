"""A picture of the `gloss serve` page at work: headless chromium, after the page opened a session
of a DAG's mesh, made a reference brush from a lasso drawn on a view image, painted about a tenth
of the faces with the screen-space brush and filled them from that reference.

    python scripts/serve_page.py --dag dags/smoke.yaml --store artifacts --mesh urchin \
        --out docs/serve_page.png

Starts `gloss serve` on a free loopback port and drives the page through Selenium as the browser
tests do (Debian chromium and chromium-driver, WebGL through SwiftShader: `make setup`). The
lasso is drawn again after the fill (the page clears a region once its brush is made), so the
picture shows the outline, the brush it made and the filled faces.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import shutil
import sys
import time
import urllib.request
from pathlib import Path

from local_server import gloss_serve  # scripts/local_server.py, beside this file

REPO = Path(__file__).resolve().parents[1]
BRUSH = "lassoed"  # the name of the reference brush the lasso makes
# the paint stroke: a circle of radius 70 px of the page about the 3D view's centre, in 32 moves
CIRCLE = [(round(70 * math.cos(math.pi * i / 16)), round(70 * math.sin(math.pi * i / 16)))
          for i in range(33)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dag", required=True)
    ap.add_argument("--store", default="artifacts")
    ap.add_argument("--mesh", required=True)
    ap.add_argument("--fraction", type=float, default=0.1, help="of the faces to paint and fill")
    ap.add_argument("--out", type=Path, default=Path("docs/serve_page.png"))
    ap.add_argument("--force", action="store_true", help="overwrite --out")
    args = ap.parse_args()
    if args.out.exists() and not args.force:
        raise SystemExit(f"{args.out} exists (--force to overwrite it)")
    for tool in ("chromium", "chromedriver"):
        if shutil.which(tool) is None:
            raise SystemExit(f"{tool} is not installed: apt install chromium chromium-driver")
    start = time.monotonic()
    with gloss_serve(Path(args.dag).resolve(), Path(args.store).resolve()) as base:
        browser = _chromium()
        try:
            faces, total = _drive(browser, base, args.mesh, args.fraction)
            png = browser.get_screenshot_as_png()
        finally:
            _delete_session(browser, base)
            browser.quit()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.{os.getpid()}.tmp")  # renamed once written
    try:
        tmp.write_bytes(png)
        os.replace(tmp, args.out)
    finally:
        tmp.unlink(missing_ok=True)
    print(f"wrote {args.out} ({len(png)} bytes): {faces} of {total} faces of {args.mesh} filled "
          f"from a lasso's brush, {time.monotonic() - start:.0f} s")


def _chromium():
    """Headless Debian chromium through Selenium, set up as the browser tests do, showing pages
    at 1400 x 900 px."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--window-size=1400,900"):
        options.add_argument(arg)
    browser = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    # the window's size counts the browser's own bars: grow it until the page gets 1400 x 900
    width, height = browser.execute_script("return [window.innerWidth, window.innerHeight]")
    browser.set_window_size(2800 - width, 1800 - height)
    return browser


def _drive(browser, base: str, mesh: str, fraction: float) -> tuple[int, int]:
    """Open a new session of `mesh`, make a brush from a lasso on its view image, paint about
    `fraction` of the faces and fill them with it, then draw the lasso again for the picture:
    (faces filled, faces of the mesh)."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    browser.get(f"{base}/")
    _wait(browser, lambda d: mesh in [o.text for o in d.find_elements(By.CSS_SELECTOR,
                                                                      "#meshes option")],
          f"the mesh {mesh} in the page's list", timeout=30)
    Select(browser.find_element(By.ID, "meshes")).select_by_visible_text(mesh)
    browser.find_element(By.ID, "new").click()
    _wait(browser, lambda d: d.execute_script("return document.body.dataset.loaded"
                                              " && document.body.dataset.view"),
          "the session's mesh, texture and view image")
    sid = browser.execute_script("return document.body.dataset.loaded")
    with urllib.request.urlopen(f"{base}/api/sessions/{sid}/mesh.json", timeout=60) as reply:
        total = len(json.loads(reply.read())["faces"])
    Select(browser.find_element(By.ID, "regionmode")).select_by_value("lasso")
    _lasso(browser)
    browser.find_element(By.ID, "refname").clear()
    browser.find_element(By.ID, "refname").send_keys(BRUSH)
    browser.find_element(By.ID, "regionref").click()
    _wait(browser, lambda d: d.find_element(By.ID, "brush").get_attribute("value") == BRUSH,
          "the brush from the lasso")
    faces = _paint(browser, round(fraction * total))
    browser.find_element(By.ID, "fill").click()
    _wait(browser, lambda d: "fill done" in d.find_element(By.ID, "status").text, "the fill")
    _lasso(browser)
    return faces, total


def _delete_session(browser, base: str) -> None:
    """Delete the session the page opened, if it did (its runs are unpinned; the fill's run
    stays cached in the store)."""
    try:
        sid = browser.execute_script("return document.body.dataset.loaded || null")
        if sid:
            request = urllib.request.Request(f"{base}/api/sessions/{sid}", method="DELETE")
            urllib.request.urlopen(request, timeout=60).close()
    except Exception as e:  # the browser or the server may be gone after a failure
        print(f"could not delete the page's session: {e}", file=sys.stderr)


def _lasso(browser) -> None:
    """Drag a free-hand outline (a wobbly loop of 48 moves, about 70 px of the page across)
    about the view image's centre."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    image = browser.find_element(By.ID, "viewregion")
    points = [(round(r * math.cos(a)), round(r * math.sin(a)))
              for a, r in ((2 * math.pi * i / 48, 35 + 6 * math.sin(6 * math.pi * i / 48))
                           for i in range(49))]
    draw = (ActionChains(browser, duration=20)
            .move_to_element_with_offset(image, *points[0]).click_and_hold())
    for (x0, y0), (x1, y1) in itertools.pairwise(points):
        draw = draw.move_by_offset(x1 - x0, y1 - y0)
    draw.release().perform()
    shown = browser.find_element(By.ID, "region").text
    if not shown.startswith("lasso of "):
        raise SystemExit(f"the lasso did not take: {shown!r}")


def _paint(browser, target: int) -> int:
    """Shift + drag a circle about the middle of the 3D view with the radius (a step of the page's
    slider) whose selection comes nearest `target` faces: the number selected."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    canvas = browser.find_element(By.CSS_SELECTOR, "#view canvas")

    def paint(step: int) -> int:
        browser.find_element(By.ID, "clear").click()
        browser.execute_script(f"document.getElementById('radius').value = '{step * 0.005:.3f}';")
        stroke = (ActionChains(browser, duration=20).key_down(Keys.SHIFT)
                  .move_to_element_with_offset(canvas, *CIRCLE[0]).click_and_hold())
        for (x0, y0), (x1, y1) in itertools.pairwise(CIRCLE):
            stroke = stroke.move_by_offset(x1 - x0, y1 - y0)
        stroke.release().key_up(Keys.SHIFT).perform()
        return int(browser.find_element(By.ID, "count").text)

    low, high = 1, 40  # the slider's steps, 0.005 to 0.2: the count grows with the radius
    while low < high:
        middle = (low + high) // 2
        low, high = (middle + 1, high) if paint(middle) < target else (low, middle)
    counts = {step: paint(step) for step in (max(1, low - 1), low)}
    return paint(min(counts, key=lambda step: abs(counts[step] - target)))


def _wait(browser, condition, what: str, timeout: float = 300):
    """Wait for `condition` of the page; stop, with the page's status, if the server reports a
    failure or it takes over `timeout` seconds."""
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    def ready(d):
        status = d.find_element(By.ID, "status").text
        if "failed" in status or "error" in status:
            raise SystemExit(f"waiting for {what}, the page says:\n{status}")
        return condition(d)

    try:
        return WebDriverWait(browser, timeout, poll_frequency=0.2).until(ready)
    except TimeoutException:
        status = browser.find_element(By.ID, "status").text
        raise SystemExit(f"no {what} after {timeout:.0f} s; the page says:\n{status}") from None


if __name__ == "__main__":
    main()
