"""Headless Chromium (Debian's chromium and chromium-driver) through Selenium: open a
generated page as a reader would, check it, and take screenshots.

Used by the browser test (tests/test_worst_case.py::test_report_in_a_real_browser) and by
``python -m studies.screenshots``.
"""
from __future__ import annotations

import contextlib
import pathlib
import shutil


class BrowserUnavailable(RuntimeError):
    """No headless Chromium here; the message says what is missing."""


def _find():
    chrome = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    driver = shutil.which("chromedriver")
    missing = [n for n, p in (("chromium", chrome), ("chromedriver (chromium-driver)", driver)) if p is None]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (pip install -e '.[dev]')")
    if missing:
        raise BrowserUnavailable("not installed: " + ", ".join(missing)
                                 + " (Debian: apt-get install chromium chromium-driver)")
    return chrome, driver


@contextlib.contextmanager
def browser(width=1280, height=900):
    """A headless Chromium window of width x height CSS pixels, its console log kept."""
    chrome, driver_path = _find()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = chrome
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              f"--window-size={width},{height}", "--hide-scrollbars", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", "--no-first-run"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    try:
        drv = webdriver.Chrome(service=Service(driver_path), options=opts)
    except Exception as e:  # a driver that cannot start (version mismatch, no display libraries)
        raise BrowserUnavailable(f"headless Chromium did not start: {str(e).splitlines()[0]}") from None
    try:
        yield drv
    finally:
        drv.quit()


def inspect(drv, path) -> dict:
    """Open a page and report what a reader would meet: every image decoded or not, the
    console's errors, and where the verdict box sits against the first screen."""
    drv.get(pathlib.Path(path).resolve().as_uri())
    facts = drv.execute_script("""
        const imgs = [...document.images].map(i => ({complete: i.complete, width: i.naturalWidth,
                                                     alt: i.alt}));
        const v = document.getElementById('verdict');
        const r = v ? v.getBoundingClientRect() : null;
        const head = v ? v.querySelector('.headline') : null;
        return {images: imgs, viewport_height: window.innerHeight,
                verdict_top: r ? r.top : null, verdict_bottom: r ? r.bottom : null,
                verdict_status: v ? v.className : null,
                verdict_headline: head ? head.innerText : null,
                verdict_visible: v ? getComputedStyle(v).visibility === 'visible' && r.height > 0 : false,
                title: document.title, page_height: document.documentElement.scrollHeight};
    """)
    facts["console_errors"] = [e["message"] for e in drv.get_log("browser") if e["level"] == "SEVERE"]
    return facts


def problems(facts: dict) -> list:
    """What a reader would trip over on an inspected page (empty: none)."""
    broken = [i["alt"] for i in facts["images"] if not (i["complete"] and i["width"] > 0)]
    return (([f"{len(broken)} images do not decode"] if broken else [])
            + ([f"console errors: {facts['console_errors'][:2]}"] if facts["console_errors"] else [])
            + ([] if facts["verdict_visible"] and 0 <= facts["verdict_top"] < facts["viewport_height"]
               else ["no verdict on the first screen"]))


def screenshot(drv, path, png, height=None):
    """A PNG of the page's top ``height`` CSS pixels (the whole page where None)."""
    drv.get(pathlib.Path(path).resolve().as_uri())
    full = drv.execute_script("return document.documentElement.scrollHeight")
    width = drv.execute_script("return window.innerWidth")
    drv.set_window_size(width, min(full, height) if height else full)
    pathlib.Path(png).parent.mkdir(parents=True, exist_ok=True)
    drv.save_screenshot(str(png))
