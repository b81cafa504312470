"""How long a run's report takes to open in headless Chromium, and how far its explorer
works: the time from navigation to the load event, the time to click every filled cell of
the grid and show its card, and how many of those cards show a GIF that loaded.

    uv run qd report runs/demo/evolve --out runs/demo/report.html
    uv run python bench/report_open.py runs/demo/report.html [--repeats 3]

Needs Chromium and chromedriver (Debian: apt-get install chromium chromium-driver).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import time
from pathlib import Path


def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    chromium = next(shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")
                    if shutil.which(n))
    options = Options()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1280,1600"):
        options.add_argument(arg)
    return webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("page", type=Path)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    from selenium.webdriver.common.by import By

    url = args.page.resolve().as_uri()
    print(f"{args.page}: {args.page.stat().st_size / 1e6:.2f} MB")
    b = browser()
    try:
        loads = []
        for _ in range(args.repeats):
            b.get("about:blank")
            b.get(url)
            loads.append(b.execute_script(
                "const t = performance.timing; return t.loadEventEnd - t.navigationStart;"))
        print(f"load event after {statistics.median(loads):.0f} ms (median of {len(loads)}; "
              f"{', '.join(f'{x:.0f}' for x in loads)})")
        buttons = b.find_elements(By.CSS_SELECTOR, ".qdgrid button[data-cell]")
        start = time.perf_counter()
        with_gif = 0
        for button in buttons:
            button.click()
            if b.find_elements(By.ID, "card-gif"):
                b.execute_script("return document.getElementById('card-gif').decode()")
                with_gif += int(b.execute_script(
                    "return document.getElementById('card-gif').naturalWidth > 0"))
        seconds = time.perf_counter() - start
        print(f"{len(buttons)} clickable cells, each card shown (and its GIF decoded) in "
              f"{1000 * seconds / max(len(buttons), 1):.0f} ms on average; {with_gif} cards "
              f"with a GIF")
        print(f"page width at a 1280 px window: "
              f"{b.execute_script('return document.documentElement.scrollWidth')} px")
    finally:
        b.quit()


if __name__ == "__main__":
    main()
