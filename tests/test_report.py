"""jaxvox.report on a hand-made run folder: the page's content, and the page in a real
headless Chromium (loads with no console message; the screenshot shows the fitness plot and
the body grids)."""
from __future__ import annotations

import base64
import io
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from handmade import fake_gif, make_run
from jaxvox.envs import draw as render
from jaxvox import report as rp

GIF_COLOR = (0, 200, 0)        # the stand-in GIFs' colour: not a voxel colour, not matplotlib's
PLOT_BLUE = (31, 119, 180)     # matplotlib's first line colour (the fitness curve)


class Elements(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def parse(text: str) -> list[tuple[str, dict]]:
    p = Elements()
    p.feed(text)
    return p.tags


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("report") / "Carrier-v0-lamarck-cx-s0"
    robots = make_run(path, [1.0, 2.0, 2.5, 3.5], method="lamarck", crossover_rate=0.5)
    order = sorted(robots, key=lambda k: (-robots[k]["fitness"], k))
    fake_gif(path / "best.gif", GIF_COLOR)
    for g, i in order[1:3]:
        fake_gif(path / f"gen_{g:02d}-id_{i:02d}.gif", GIF_COLOR)
    return path, robots, order


def ancestors(robots, key):
    out, todo = set(), [key]
    while todo:
        k = todo.pop()
        if k not in out:
            out.add(k)
            todo += [tuple(p) for p in robots[k]["parents"]]
    return out


def test_page_content(run, tmp_path):
    path, robots, order = run
    out = rp.report(path, tmp_path / "r.html", render=False)
    text = out.read_text()
    tags = parse(text)
    # self-contained: every image inline, nothing fetched
    srcs = [a.get("src", "") for t, a in tags if t in ("img", "script", "link")
            if "src" in a or "href" in a]
    assert srcs and all(s.startswith("data:") for s in srcs), srcs
    assert not [a for t, a in tags if t == "link"]
    plot = [a for t, a in tags if t == "img" and a.get("id") == "fitness-plot"]
    assert len(plot) == 1
    png = base64.b64decode(plot[0]["src"].split(",", 1)[1])
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    gifs = [a for t, a in tags if t == "img" and a["src"].startswith("data:image/gif")]
    assert len(gifs) == 3
    assert base64.b64decode(gifs[0]["src"].split(",", 1)[1]) == (path / "best.gif").read_bytes()
    # the robot table: one row per robot, controller kind as the folder says
    rows = [a for t, a in tags if t == "tr" and a.get("id", "").startswith("r")]
    assert sorted(rows_id["id"] for rows_id in rows) == sorted(f"r{g}-{i}" for g, i in robots)
    n_inh = sum(r["inherited"] for r in robots.values())
    assert 0 < n_inh < len(robots)
    assert len(re.findall(r'<td class="inherited">inherited</td>', text)) == n_inh
    assert len(re.findall(r'<td class="fresh">fresh</td>', text)) == len(robots) - n_inh
    # the lineage: exactly the best robot's ancestors (both parents of a crossover)
    best = order[0]
    start = text.index('id="lineage"')
    lin = text[start:text.index("<details", start)]
    shown = {tuple(map(int, m)) for m in re.findall(r'class="node" href="#r(\d+)-(\d+)"', lin)}
    assert shown == ancestors(robots, best) and len(shown) >= 3
    assert any(robots[k]["operator"] == "crossover" for k in shown)
    assert "<b>gen 0</b>" in lin
    # the body grids: one per table row, best card and lineage node; colours as render's
    grids = text.count('<svg class="body-grid"')
    assert grids == len(robots) + 3 + len(shown)
    body = np.asarray(robots[best]["body"])
    cell = "#%02x%02x%02x" % render.COLORS[int(body[body > 0][0])]
    assert cell in text
    assert "config.json" in text and "<th>crossover_rate</th><td>0.5</td>" in text


def _chromium():
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("Chromium is not installed (Debian package `chromium`; .ci/run installs "
                    "it where apt-get works)")
    return exe


def chromium_shot(exe: str, page: Path, shot: Path, profile: Path):
    """Load `page` headless; (console messages, screenshot as an (H, W, 3) array)."""
    p = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu",
                        "--disable-background-networking", "--disable-component-update",
                        "--disable-sync", "--no-first-run", "--hide-scrollbars",
                        f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
                        "--window-size=1280,1600", f"--screenshot={shot}",
                        page.resolve().as_uri()],
                       capture_output=True, text=True, timeout=180)
    assert shot.exists(), p.stderr[-3000:]
    from PIL import Image
    im = np.asarray(Image.open(io.BytesIO(shot.read_bytes())).convert("RGB"))
    console = [ln for ln in p.stderr.splitlines() if ":CONSOLE" in ln]
    return console, im


def count(im, rgb) -> int:
    return int(np.all(im == np.asarray(rgb, np.uint8), axis=-1).sum())


def test_page_in_headless_chromium(run, tmp_path):
    exe = _chromium()
    path, robots, order = run
    page = rp.report(path, tmp_path / "report.html", render=False)
    console, im = chromium_shot(exe, page, tmp_path / "shot.png", tmp_path / "profile")
    assert console == [], console
    assert len(np.unique(im.reshape(-1, 3), axis=0)) > 50          # not a blank page
    assert count(im, PLOT_BLUE) > 100                                # the fitness curve
    grid_px = sum(count(im, render.COLORS[v]) for v in (3, 4))       # actuator voxels
    assert grid_px > 300, grid_px
    assert count(im, GIF_COLOR) > 1000                               # the best robot's GIF
    # the check can fail: one image's data broken -> the page's script says so on the console
    bad = tmp_path / "broken.html"
    text = page.read_text()
    i = text.index("data:image/png;base64,") + len("data:image/png;base64,")
    bad.write_text(text[:i] + "AAAA" + text[i + 40:])
    console, im2 = chromium_shot(exe, bad, tmp_path / "shot2.png", tmp_path / "profile")
    assert any("report image failed to load: fitness plot" in ln for ln in console), console
    assert count(im2, PLOT_BLUE) < 10


def test_wide_tables_wrap_inside_the_page(tmp_path):
    # the claims table is the widest the report shows (15 columns, sentences, long tokens)
    exe = _chromium()
    header = ["setting", "claim", "paper", "measured", "verdict", "pairs", "mean_difference",
              "ci95_low", "ci95_high", "p_one_sided", "detectable_at_80pct_power",
              "pairs_for_paper_effect", "unit", "testable", "why_not"]
    row = ["Carrier-v0-population10-budget40", "lamarck: fewer robots trained to reach the "
           "baseline's final best", "42% fewer", "first evaluation 1.141 (inherited) vs 0.029 "
           "(fresh); lamarck +1.112 over 18 twins (same bodies), 95% CI [+0.761, +1.462]",
           "undecided at this power", 5, 12.3456789, -3.21, 40.5, 0.15625, 35.9,
           13, "percent of the baseline's mean final best, per seed", "yes",
           "benchmarks/results/codesign/carrier-ga-cpu/Carrier-v0-lamarck-cx-s0/gen_01"]
    ok = tmp_path / "wide.html"
    ok.write_text(rp.page("wide", rp.html_table(header, [row] * 4, "claims")))
    console, _ = chromium_shot(exe, ok, tmp_path / "wide.png", tmp_path / "profile")
    assert console == [], console
    # the check can fail: an element wider than the window is reported on the console
    bad = tmp_path / "too-wide.html"
    bad.write_text(rp.page("too wide", '<div style="width: 3000px">x</div>'))
    console, _ = chromium_shot(exe, bad, tmp_path / "bad.png", tmp_path / "profile")
    assert any("report overflows the page width" in ln for ln in console), console
