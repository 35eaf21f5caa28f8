"""A static HTML report of a run folder or of an experiment folder (one file, no server).

    python -m jaxvox.report runs/walker-lamarck        # writes runs/walker-lamarck/report.html
    python -m jaxvox.report runs/exp-paper --out paper.html    # an experiment: analysis, runs

A run's page: its config, the fitness plot (best fitness against robots trained), the best
robots with their GIFs, the lineage of the best robot back to generation 0 (every ancestor,
both parents of a crossover), and the table of every robot (body drawn as a grid, fitness,
operator, parents, inherited or fresh). An experiment's page adds the manifest and the
analysis (`jaxvox.analysis`: Figures 6 and 7, the tables, which claims the protocol can test)
above one section per run.

Everything is inline (images as base64 data URIs), so the file can be mailed or opened from
disk. GIFs are the run's `best.gif` and `gen_GG-id_II.gif` files where present (the names
`python -m jaxvox.render` writes); missing ones are rendered with `jaxvox.replay` and kept
there (`--gifs 0`: none rendered). A tiny script reports an image that fails to load on the
browser console.
"""
from __future__ import annotations

import argparse
import base64
import html
import math
import sys
from pathlib import Path

import numpy as np

import sim
from jaxvox import analysis as an
from jaxvox.codesign import runfolder as rf
from jaxvox.codesign.runfolder import RunFolderError
from jaxvox.envs.draw import COLORS
from jaxvox.manifest import read_manifest, wall_s
from jaxvox.viz import plot, replay

_NAMES = {0: "empty", 1: "rigid", 2: "soft", 3: "horizontal actuator", 4: "vertical actuator",
          5: "fixed"}

CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em; color: #222; max-width: 1200px; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; }
table { border-collapse: collapse; font-size: 0.85em; max-width: 100%; }
td, th { border: 1px solid #ccc; padding: 2px 6px; text-align: left; vertical-align: middle;
         overflow-wrap: anywhere; }
th { background: #f2efe6; }
.num { text-align: right; font-variant-numeric: tabular-nums; }
.inherited { color: #1b6d2f; } .fresh { color: #7a4a00; }
svg.body-grid { display: block; }
.cards { display: flex; flex-wrap: wrap; gap: 12px; }
.card { border: 1px solid #ccc; padding: 6px; font-size: 0.85em; }
.lineage-gen { display: flex; flex-wrap: wrap; gap: 8px; align-items: flex-start; margin: 4px 0; }
.muted { color: #777; }
"""

SCRIPT = """
window.addEventListener('load', function () {
  document.querySelectorAll('img').forEach(function (im) {
    if (!im.complete || im.naturalWidth === 0) {
      console.error('report image failed to load: ' + (im.alt || im.id || '?'));
    }
  });
  var page = document.documentElement;
  if (page.scrollWidth > page.clientWidth + 1) {
    console.error('report overflows the page width: ' + page.scrollWidth + ' > ' +
                  page.clientWidth + ' px');
  }
});
"""


def esc(s) -> str:
    return html.escape(str(s), quote=True)


def data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def img(data: bytes, mime: str, alt: str, id_: str | None = None, width=None) -> str:
    a = f' id="{esc(id_)}"' if id_ else ""
    w = f' width="{width}"' if width else ""
    return f'<img{a}{w} alt="{esc(alt)}" src="{data_uri(data, mime)}">'


def body_svg(body, cell: int = 10) -> str:
    """The 5x5 body as an inline SVG grid, one square per voxel, in jaxvox.envs.draw's colours."""
    body = np.asarray(body)
    H, W = body.shape
    rects = []
    for r in range(H):
        for c in range(W):
            v = int(body[r, c])
            fill = "#ffffff" if v == 0 else "#%02x%02x%02x" % COLORS.get(v, (255, 0, 255))
            rects.append(f'<rect x="{c * cell}" y="{r * cell}" width="{cell}" height="{cell}" '
                         f'fill="{fill}" stroke="#bbbbbb" stroke-width="0.5">'
                         f'<title>{_NAMES.get(v, v)}</title></rect>')
    return (f'<svg class="body-grid" xmlns="http://www.w3.org/2000/svg" width="{W * cell}" '
            f'height="{H * cell}" viewBox="0 0 {W * cell} {H * cell}">{"".join(rects)}</svg>')


def _fit(f) -> str:
    if f is None:
        return '<span class="muted">not trained</span>'
    return f"{f:.4f}" if math.isfinite(f) else str(f)


def _anchor(prefix: str, gen: int, slot: int) -> str:
    return f"{prefix}r{gen}-{slot}"


# ---------------------------------------------------------------------------------------------
# a run
# ---------------------------------------------------------------------------------------------


def load_robots(run: Path) -> tuple[dict, list[dict], dict]:
    """(config, generation records, {(gen, id): info}) of a run folder's finished generations."""
    run = Path(run)
    cfg = rf.read_json(run / rf.CONFIG)
    recs, robots = [], {}
    for g in rf.finished_generations(run):
        rec = rf.read_json(rf.gen_dir(run, g) / rf.GENERATION)
        recs.append(rec)
        for slot in rec["born"]:
            robots[(g, slot)] = rf.load_robot_info(run, g, slot)
    return cfg, recs, robots


def ranked(robots: dict) -> list[tuple[int, int]]:
    """Trained robots, fittest first (ties: earlier generation, lower slot)."""
    ok = [k for k, r in robots.items() if r["fitness"] is not None]
    return sorted(ok, key=lambda k: (-(robots[k]["fitness"] if math.isfinite(
        robots[k]["fitness"]) else -math.inf), k))


def lineage(robots: dict, start: tuple[int, int]) -> dict[int, list[tuple[int, int]]]:
    """Every ancestor of `start` (and itself), by generation of birth."""
    seen, todo = set(), [start]
    while todo:
        k = todo.pop()
        if k in seen or k not in robots:
            continue
        seen.add(k)
        todo += [tuple(p) for p in robots[k]["parents"]]
    out: dict[int, list] = {}
    for k in sorted(seen):
        out.setdefault(k[0], []).append(k)
    return out


def gif_bytes(run: Path, key: tuple[int, int], best: tuple[int, int] | None, render: bool,
              log=print) -> bytes | None:
    """The robot's GIF from the run folder, rendered (and kept there) if missing."""
    run = Path(run)
    g, slot = key
    path = run / f"gen_{g:02d}-id_{slot:02d}.gif"
    if key == best and (run / "best.gif").exists():
        return (run / "best.gif").read_bytes()
    if path.exists():
        return path.read_bytes()
    if not render:
        return None
    try:
        replay.robot_gif(run, g, slot, path)
    except (RunFolderError, ImportError) as e:
        log(f"no GIF of gen {g} id {slot}: {e}")
        return None
    log(f"rendered {path}")
    return path.read_bytes()


def run_section(run: Path, n_gifs: int = 3, prefix: str = "", render: bool = True,
                first: bool = True, log=print) -> str:
    """The HTML of one run (config, fitness plot, best robots, lineage, robot table)."""
    run = Path(run)
    cfg, recs, robots = load_robots(run)
    order = ranked(robots)
    best = order[0] if order else None
    n_trained = recs[-1]["n_trained"] if recs else 0
    out = [f'<section class="run" id="{prefix}run">',
           f"<h2>Run {esc(run.name)}</h2>" if not first else "",
           f'<p>{esc(cfg["task"])}, method {esc(cfg["method"])}, crossover rate '
           f'{esc(cfg["crossover_rate"])}, seed {esc(cfg["seed"])}: {n_trained} of '
           f'{esc(cfg["budget"])} robots trained in {len(recs)} generation(s); best fitness '
           f'{_fit(robots[best]["fitness"]) if best else "-"}'
           + (f' (gen {best[0]} id {best[1]})' if best else "") + "</p>"]
    # config
    rows = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in cfg.items())
    out.append(f'<details{" open" if first else ""}><summary>config.json</summary>'
               f'<table class="config">{rows}</table></details>')
    # fitness plot
    fig = plot.figure([run], title=f"{run.name}: best fitness vs robots trained")
    out.append("<h3>Best fitness against robots trained</h3>")
    out.append(img(_png(fig), "image/png", "fitness plot", id_=f"{prefix}fitness-plot"))
    # best robots
    out.append("<h3>Best robots</h3>")
    if not order:
        out.append('<p class="muted">no trained robot yet</p>')
    cards = []
    for rank, k in enumerate(order[:max(n_gifs, 1)]):
        r = robots[k]
        gif = gif_bytes(run, k, best, render and rank < n_gifs, log) if rank < n_gifs else None
        g = img(gif, "image/gif", f"gen {k[0]} id {k[1]} episode", width=288) if gif else \
            '<p class="muted">no GIF</p>'
        cards.append(f'<div class="card best-robot"><b>#{rank + 1}</b> '
                     f'<a href="#{_anchor(prefix, *k)}">gen {k[0]} id {k[1]}</a>, fitness '
                     f'{_fit(r["fitness"])}{body_svg(r["body"], 14)}{g}</div>')
    out.append(f'<div class="cards">{"".join(cards)}</div>')
    # lineage
    if best is not None:
        lin = lineage(robots, best)
        out.append(f'<h3>Lineage of the best robot (gen {best[0]} id {best[1]}) back to '
                   f'generation 0</h3><div class="lineage" id="{prefix}lineage">')
        for g in sorted(lin, reverse=True):
            nodes = []
            for k in lin[g]:
                r = robots[k]
                par = ", ".join(f'<a href="#{_anchor(prefix, *p)}">gen {p[0]} id {p[1]}</a>'
                                for p in r["parents"]) or "sampled"
                nodes.append(f'<div class="card"><a class="node" '
                             f'href="#{_anchor(prefix, *k)}">gen {k[0]} id {k[1]}</a><br>'
                             f'{body_svg(r["body"], 10)}fitness {_fit(r["fitness"])}<br>'
                             f'{esc(r["operator"])} of {par}</div>')
            out.append(f'<div class="lineage-gen"><b>gen {g}</b>{"".join(nodes)}</div>')
        out.append("</div>")
    # every robot
    head = ("<tr><th>gen</th><th>id</th><th>body</th><th>fitness</th><th>best update</th>"
            "<th>operator</th><th>parents</th><th>controller</th></tr>")
    trs = []
    for k in sorted(robots):
        r = robots[k]
        par = ", ".join(f'<a href="#{_anchor(prefix, *p)}">gen {p[0]} id {p[1]}</a>'
                        for p in r["parents"]) or "-"
        if r.get("cut"):
            par += f' <span class="muted">(cut axis {r["cut"][0]} at {r["cut"][1]})</span>'
        kind = "inherited" if r["inherited"] else "fresh"
        trs.append(f'<tr id="{_anchor(prefix, *k)}"><td class="num">{k[0]}</td>'
                   f'<td class="num">{k[1]}</td><td>{body_svg(r["body"], 8)}</td>'
                   f'<td class="num">{_fit(r["fitness"])}</td>'
                   f'<td class="num">{esc(r.get("best_update", "-"))}</td>'
                   f'<td>{esc(r["operator"])}</td><td>{par}</td>'
                   f'<td class="{kind}">{kind}</td></tr>')
    out.append(f'<details{" open" if first else ""}><summary>All {len(robots)} robots'
               f'</summary><table class="robots">{head}{"".join(trs)}</table></details>')
    out.append("</section>")
    return "\n".join(out)


def _png(fig) -> bytes:
    return an.png_bytes(fig)


# ---------------------------------------------------------------------------------------------
# an experiment
# ---------------------------------------------------------------------------------------------


def experiment_sections(exp: Path, n_gifs: int, render: bool, log=print) -> str:
    exp = Path(exp)
    m = read_manifest(exp)
    p = m["protocol"]
    out = [f"<p>protocol <b>{esc(p['name'])}</b>: {esc(p['about'])}</p>",
           f"<p>arms: {esc(', '.join(m['arms']))}; generation 0 "
           f"{'shared by the arms of a seed' if m['share_gen0'] else 'trained by every run'}; "
           f"jaxvox commit {esc(m.get('jaxvox_commit'))}</p>"]
    trs = []
    for r in m["runs"]:
        run = exp / r["folder"]
        n = 0
        if (run / rf.CONFIG).exists():
            gens = rf.finished_generations(run)
            if gens:
                n = rf.read_json(rf.gen_dir(run, gens[-1]) / rf.GENERATION)["n_trained"]
        link = f'<a href="#{esc(r["folder"])}-run">{esc(r["folder"])}</a>' if n else \
            esc(r["folder"])
        trs.append(f"<tr><td>{link}</td><td>{esc(r['task'])}</td><td>{esc(r['arm'])}</td>"
                   f"<td class='num'>{r['seed']}</td><td class='num'>{n}</td>"
                   f"<td>{esc(r['status'])}</td><td class='num'>{wall_s(r):.0f}</td>"
                   f"<td>{esc(r.get('gen0_from') or '-')}</td></tr>")
    out.append("<h2>Runs</h2><table id='runs'><tr><th>folder</th><th>task</th><th>arm</th>"
               "<th>seed</th><th>robots trained</th><th>status</th><th>wall s</th>"
               "<th>generation 0 from</th></tr>" + "".join(trs) + "</table>")
    runs = [exp / r["folder"] for r in m["runs"]
            if (exp / r["folder"] / rf.CONFIG).exists()
            and rf.finished_generations(exp / r["folder"])]
    if runs:
        res = an.analyse(runs)
        out.append("<h2>Analysis</h2>")
        for name, s in res["settings"]:
            out.append(f"<h3>{esc(name)}</h3>")
            out.append(img(_png(an.fitness_figure(name, s)), "image/png",
                           f"{name} fitness figure", id_=f"fig6-{name}"))
            if any(d["jumpstart"] for d in s["arms"].values()):
                out.append(img(_png(an.jumpstart_figure(name, s)), "image/png",
                               f"{name} jump-start figure", id_=f"fig7-{name}"))
        for key, title in an.HEADLINE_TABLES.items():
            header, rows = res["tables"][key]
            if rows:
                out.append(f"<h3>{esc(title)}</h3>" + html_table(header, rows, key))
    for run in runs:
        out.append(run_section(run, n_gifs, prefix=f"{run.name}-", render=render,
                               first=False, log=log))
    return "\n".join(out)


def html_table(header, rows, id_=None) -> str:
    a = f' id="{esc(id_)}"' if id_ else ""
    h = "".join(f"<th>{esc(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{esc(an.fmt(v))}</td>" for v in r) + "</tr>"
                   for r in rows)
    return f"<table{a}><tr>{h}</tr>{body}</table>"


def page(title: str, body: str) -> str:
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body>"
            f"<h1>{esc(title)}</h1>\n{body}\n<script>{SCRIPT}</script></body></html>\n")


def report(path: Path, out: Path | None = None, n_gifs: int | None = None,
           render: bool = True, log=print) -> Path:
    """Write the report of a run folder or experiment folder; returns the HTML file."""
    path = Path(path)
    if (path / "experiment.json").exists():
        body = experiment_sections(path, 1 if n_gifs is None else n_gifs, render, log)
        title = f"jaxvox experiment {path.name}"
    elif (path / rf.CONFIG).exists():
        body = run_section(path, 3 if n_gifs is None else n_gifs, render=render, log=log)
        title = f"jaxvox run {path.name}"
    else:
        raise RunFolderError(f"{path} is neither a run folder ({rf.CONFIG}) nor an "
                             f"experiment folder (experiment.json)")
    out = Path(out) if out else path / "report.html"
    rf.write_bytes(out, page(title, body).encode("utf-8"))
    return out


def main(argv=None) -> int:
    sim.enable_x64()                            # GIFs replay robots in the simulator
    p = argparse.ArgumentParser(prog="python -m jaxvox.report",
                                description="One self-contained static HTML page of a run or "
                                            "an experiment (config, fitness plot, robots, "
                                            "GIFs, lineage; for an experiment the analysis).")
    p.add_argument("path", help="run folder (python -m jaxvox.evolve) or experiment folder "
                                "(python -m jaxvox.experiment)")
    p.add_argument("--out", default=None, help="HTML file (default PATH/report.html)")
    p.add_argument("--gifs", type=int, default=None,
                   help="GIFs of the N best robots per run (default 3 for a run, 1 per run "
                        "of an experiment); missing ones are rendered")
    p.add_argument("--no-render", action="store_true",
                   help="only embed GIFs already in the run folders")
    ns = p.parse_args(argv)
    try:
        out = report(Path(ns.path), ns.out, ns.gifs, render=not ns.no_render)
    except RunFolderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
