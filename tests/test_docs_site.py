"""The docs site (``make docs``: Sphinx, MyST, furo) builds with warnings as errors, and in a real
browser (Playwright driving Debian's headless Chromium) every page loads, every image shows and
every internal link, anchors included, resolves."""

from __future__ import annotations

import functools
import http.server
import pathlib
import shutil
import subprocess
import sys
import threading
import urllib.parse

import pytest

from helpers import ROOT

pytestmark = pytest.mark.slow

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# flags for a closed network (docs of the machine: without them Chromium keeps trying Google's hosts)
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
                           str(ROOT / "docs"), str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "WARNING" not in proc.stderr, proc.stderr
    return out


def test_the_site_has_a_page_per_doc_an_env_card_per_game_and_the_api(site):
    pages = {p.relative_to(site).as_posix() for p in site.rglob("*.html")}
    for doc in (ROOT / "docs").glob("*.md"):
        assert f"{doc.stem}.html" in pages, doc.name
    from qcp_envs.cards import card_name
    from qcp_envs.registration import BUILTIN_GAMES

    for name in [*(card_name(env_id) for env_id in BUILTIN_GAMES), "rendezvous"]:  # and the example game's
        card = (site / "games" / f"{name}.html").read_text()
        for needed in ("MultiDiscrete", "Actions", "Observation", "Arguments", "Version history",
                       f'src="../_images/{name}.gif"'):
            assert needed in card, (name, needed)
    assert "qcp_agents.QCP" in (site / "api.html").read_text()
    if (ROOT / "docs" / "results" / "results.md").is_file():
        assert {"results/results.html", "results/claims.html"} <= pages


@pytest.fixture(scope="module")
def served(site):
    handler = functools.partial(_QuietHandler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/"
    server.shutdown()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


@pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium (Debian: apt-get install chromium; .ci/run installs it)")
def test_every_page_loads_its_images_and_internal_links_in_a_browser(site, served):
    from playwright.sync_api import sync_playwright

    pages = sorted(p.relative_to(site).as_posix() for p in site.rglob("*.html") if not p.name.startswith("_"))
    broken_images, broken_links, anchors = {}, set(), {}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page()

        def ids_of(url: str) -> set[str] | None:
            if url not in anchors:
                response = page.goto(url, wait_until="load")
                anchors[url] = (set(page.eval_on_selector_all("[id]", "els => els.map(e => e.id)"))
                                if response is not None and response.ok else None)
            return anchors[url]

        links = {}
        for name in pages:
            url = served + name
            response = page.goto(url, wait_until="load")
            assert response is not None and response.ok, name
            missing = page.eval_on_selector_all(
                "img", "els => els.filter(e => !(e.complete && e.naturalWidth > 0)).map(e => e.getAttribute('src'))")
            if missing:
                broken_images[name] = missing
            anchors[url] = set(page.eval_on_selector_all("[id]", "els => els.map(e => e.id)"))
            links[name] = page.eval_on_selector_all("a[href]", "els => els.map(e => e.href)")
        for name, hrefs in links.items():
            for href in hrefs:
                target, _, fragment = href.partition("#")
                if not target.startswith(served):
                    continue  # external links are not this site's to check
                if target.endswith("/"):
                    target += "index.html"
                path = urllib.parse.unquote(target[len(served):])
                if not (site / path).is_file():
                    broken_links.add((name, href))
                elif fragment and target.endswith(".html") and fragment not in (ids_of(target) or set()):
                    broken_links.add((name, href))
        browser.close()
    assert len(pages) >= 15
    assert not broken_images, broken_images
    assert not broken_links, sorted(broken_links)[:20]


def test_every_page_has_one_menu_entry(site):
    """The side menu (furo's sidebar tree, on the first page) lists each page once: no two entries
    share a target page or a text (a page with several H1s would get an entry per H1)."""
    from html.parser import HTMLParser

    class Sidebar(HTMLParser):
        def __init__(self):
            super().__init__()
            self.depth, self.link, self.entries = 0, None, []

        def handle_starttag(self, tag, attrs):
            attrs = dict(attrs)
            if tag == "div" and (self.depth or "sidebar-tree" in (attrs.get("class") or "").split()):
                self.depth += 1  # the divs inside the sidebar tree, itself included
            if self.depth and tag == "a" and "reference" in (attrs.get("class") or "").split():
                self.link = [attrs.get("href", ""), ""]

        def handle_data(self, data):
            if self.link is not None:
                self.link[1] += data

        def handle_endtag(self, tag):
            if tag == "a" and self.link is not None:
                self.entries.append((self.link[0].partition("#")[0], " ".join(self.link[1].split())))
                self.link = None
            elif tag == "div" and self.depth:
                self.depth -= 1

    parser = Sidebar()
    parser.feed((site / "index.html").read_text())
    hrefs = [h for h, _ in parser.entries]
    texts = [t for _, t in parser.entries]
    assert len(parser.entries) >= 15, parser.entries
    assert len(set(hrefs)) == len(hrefs), sorted(h for h in hrefs if hrefs.count(h) > 1)
    assert len(set(texts)) == len(texts), sorted(t for t in texts if texts.count(t) > 1)
    assert "leaderboard/index.html" in hrefs


@pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium (Debian: apt-get install chromium; .ci/run installs it)")
def test_the_leaderboard_fits_a_laptop_screen(site, served):
    """The leaderboard at 1280 x 800 (a laptop): the page does not scroll sideways and no table's
    wrapper (furo's ``.table-wrapper``, ``overflow-x: auto``) scrolls either."""
    from playwright.sync_api import sync_playwright

    if not (ROOT / "docs" / "results" / "results.csv").is_file():
        pytest.skip("no run of record in docs/results/")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        response = page.goto(served + "leaderboard/index.html", wait_until="load")
        assert response is not None and response.ok
        width = page.evaluate("document.documentElement.scrollWidth")
        tables = page.eval_on_selector_all(
            "article table", "els => els.map(t => { const w = t.closest('.table-wrapper') || t.parentElement;"
            " return [w.scrollWidth, w.clientWidth, t.rows[0].cells.length]; })")
        browser.close()
    assert width <= 1280, f"the page is {width} px wide at 1280"
    assert len(tables) >= 4, tables  # across games, one per game, the claims
    scrolling = [t for t in tables if t[0] > t[1] + 1]
    assert not scrolling, f"tables scroll sideways at 1280 px (scrollWidth, clientWidth, columns): {scrolling}"
