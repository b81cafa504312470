"""The report in a real browser: headless Chromium, driven by Selenium, opens the page from
file://, clicks a cell and reads that cell's card; the filters and the table's sorting work.
Needs Debian's `chromium` and `chromium-driver` (.ci/run installs them); without them the test
is skipped and says why."""

from __future__ import annotations

import shutil

import pandas as pd
import pytest
from typer.testing import CliRunner

from playstyle_eval.reevaluate import win_rate_text
from qd_cli.main import app

runner = CliRunner()
# The sizes of tests/test_playstyle_cli.py and tests/test_league.py: their compiled programs
# are shared through the test run's compilation cache.
REEVAL = ["--num-envs", "32", "--elite-batch", "2"]
LEAGUE = ["--num-envs", "32", "--pair-batch", "9"]


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result


def _browser():
    chromium = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")
                     if shutil.which(n)), None)
    driver = shutil.which("chromedriver")
    if chromium is None or driver is None:
        pytest.skip("no Chromium browser or chromedriver on PATH: install Debian's chromium "
                    "and chromium-driver (`.ci/run` does) to run the report's browser test")
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1280,1600"):
        options.add_argument(arg)
    return webdriver.Chrome(service=Service(driver), options=options)


@pytest.fixture(scope="module")
def report_run(builtin_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("report_browser") / "run"
    shutil.copytree(builtin_run, out)
    invoke("reevaluate", out, *REEVAL, "--all-cells")
    invoke("render", out, "--strong")
    invoke("league", out, "--cells", "32,77", "--include-heuristic", *LEAGUE)
    # The page elsewhere than the run: its GIF links are relative to where it is.
    page = out.parent / "pages" / "report.html"
    invoke("report", out, "--out", page)
    return out, page


def test_render_strong_makes_a_gif_for_every_strong_cell_only(report_run):
    out, _ = report_run
    table = pd.read_csv(out / "reevaluation.csv", keep_default_na=False)
    strong = table[table["win_rate"] >= 0.8]
    assert len(strong) >= 1  # the bundled team wins
    gifs = {p.name for p in (out / "gifs").glob("cell_*.gif")}
    played = strong.sort_values("win_rate", ascending=False).drop_duplicates("played_cell")
    assert gifs == {f"cell_{c}.gif" for c in played["cell"]}
    assert "cell_77.gif" not in gifs  # the random team is not strong


def test_a_click_on_a_cell_shows_its_team_card(report_run):
    from selenium.webdriver.common.by import By

    out, page = report_run
    table = pd.read_csv(out / "reevaluation.csv", keep_default_na=False).set_index("cell")
    row = table.loc[32]
    played = int(row["played_cell"])
    browser = _browser()
    try:
        browser.get(page.resolve().as_uri())
        browser.find_element(By.CSS_SELECTOR, f".qdgrid button[data-cell='{played}']").click()
        card = browser.find_element(By.ID, "card")
        assert browser.find_element(By.ID, "card-title").text == f"cell {played}"
        assert win_rate_text(row) in card.text
        assert f"{row['movement_share']:.2f} (stored {row['stored_movement_share']:.2f})" \
            in card.text
        gif = browser.find_element(By.ID, "card-gif")
        assert gif.get_attribute("src").endswith("/run/gifs/cell_32.gif")
        # The GIF really loaded from its file, next to the page's directory.
        assert browser.execute_script(
            "const g = document.getElementById('card-gif');"
            "return g.complete && g.naturalWidth;") > 0
        assert "qd export-elite" in card.text and "--format onnx" in card.text
        assert "beats" in browser.find_element(By.ID, "card-league").text

        weak = int(table.loc[77, "played_cell"])
        button = browser.find_element(By.CSS_SELECTOR, f".qdgrid button[data-cell='{weak}']")
        assert button.is_enabled()
        browser.execute_script("const s = document.getElementById('min-win'); s.value = 80;"
                               "s.dispatchEvent(new Event('input'));")
        assert not button.is_enabled()
        rows = browser.find_elements(By.CSS_SELECTOR, "table.elites tbody tr")
        shown = {int(r.get_attribute("data-cell")) for r in rows if r.is_displayed()}
        assert shown == set(table.index[table["win_rate"] >= 0.8])
        browser.execute_script("const s = document.getElementById('min-win'); s.value = 0;"
                               "s.dispatchEvent(new Event('input'));")

        # Sorting by win rate, highest first.
        header = browser.find_element(By.XPATH, "//table[@class='elites']//th[3]")
        header.click()
        first = browser.find_elements(By.CSS_SELECTOR, "table.elites tbody tr")[0]
        assert int(first.get_attribute("data-cell")) == int(table["win_rate"].idxmax())
    finally:
        browser.quit()
