"""Markdown tables for docs/results.md and README.md, rendered from the JSON the evaluation commands write.

    python -m torchhand.eval.report [--results docs/results] README.md docs/results.md

Each Markdown file marks its generated tables with a pair of HTML comments::

    <!-- results:NAME -->
    ...replaced by table NAME...
    <!-- /results -->

and everything outside the pairs is left as it is.  The JSON files in ``--results`` are named after the
command that wrote them (the tables print that command under them):

- ``seeds-PRESET[-PART].json``: ``torchhand eval msra14 DATA --config PRESET.yaml --seeds ... --json ...``;
  several parts of one preset are merged by seed (a seed present twice must hold the same numbers).
- ``table2-sSCALE[-PART].json``: ``torchhand eval table2 DATA --json ...`` at that scale; parts of one
  scale (e.g. ``--methods forth`` in ``table2-s1.1-forth.json``) are merged.
- ``table1.json``: ``torchhand eval single-frame DATA --compile --json ...``.
- ``onefr-PRESET.json``: ``torchhand eval msra14 DATA --config PRESET.yaml --protocol one-frame --json ...``.
- ``presets-speed.json``: ``python benchmarks/bench_presets.py --json ...`` (optional in ``presets``).

Tables: ``presets`` (one line per preset), ``speed`` (the presets' optimizer times), ``seeds`` (every seed), ``table2`` (all scales) and
``table2-summary`` (scale 1.1), ``table1`` and ``table1-summary``, ``onefr``.  A table whose JSON is missing
raises FileNotFoundError: no table is left silently stale.
"""
from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

import numpy as np
from scipy import stats

from .metrics import SUCCESS_MM
from .single_frame import LEVEL_NAMES, PAPER_SYN
from .table2 import PAPER_SUBJECT1, ROWS

PRESETS = ("default", "paper", "realtime", "fast", "accurate")
# One line per preset for the README's table: what it changes against the paper's settings.
PRESET_NOTES = {
    "default": "Levenberg-Marquardt ICP steps on all 26 parameters (2 x 5 generations), elitist, "
               "`init_from_last`, visible-skin spheres, wristband-free segmentation",
    "paper": "the paper's settings: 32 particles, 20 generations, 10 ICP steps, k = 4",
    "realtime": "paper, correspondences searched once per generation, 14 generations",
    "fast": "paper with 24 particles and 10 generations",
    "accurate": "paper + subset ICP step, elitist ICP-PSO, `init_from_last`, visible-skin spheres",
}
_BLOCK = re.compile(r"(<!-- results:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /results -->)", re.S)
_DATA = "out/data_s{scale:g}"


def _load(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None


def seed_runs(results: Path, preset: str) -> dict:
    """All tracking seeds of ``preset`` in ``results``: {"seeds": [...], "error_mm": [...] (per seed mean),
    "success": [...] (per seed), "fps": [...], "scale", "frames", "files"}, sorted by seed.  Raises
    FileNotFoundError when no file holds the preset and ValueError when two files disagree on a seed."""
    files = sorted(results.glob(f"seeds-{preset}.json")) + sorted(results.glob(f"seeds-{preset}-*.json"))
    if not files:
        raise FileNotFoundError(f"no seeds-{preset}*.json in {results}")
    by_seed, meta = {}, None
    for f in files:
        r = _load(f)
        if len(r["runs"]) != len(r["seeds"]):
            raise ValueError(f"{f}: {len(r['seeds'])} seeds but {len(r['runs'])} runs")
        m = (r["scale"], tuple(r["frames"]), r["method"], r["finger_init"])
        if meta is not None and m != meta:
            raise ValueError(f"{f}: scale/frames/method {m} differ from {files[0]}'s {meta}")
        meta = m
        for sd, run in zip(r["seeds"], r["runs"]):
            row = (run["mean_error_mm"], run["success_rate"], run["fps"])
            if sd in by_seed and by_seed[sd][:2] != row[:2]:
                raise ValueError(f"seed {sd} of {preset} holds different errors in two files ({f})")
            by_seed[sd] = row
    seeds = sorted(by_seed)
    return {"seeds": seeds, "error_mm": [by_seed[s][0] for s in seeds], "success": [by_seed[s][1] for s in seeds],
            "fps": [by_seed[s][2] for s in seeds], "scale": meta[0], "frames": list(meta[1]),
            "method": meta[2], "finger_init": meta[3], "files": [f.name for f in files]}


def mean_ci(values) -> tuple[float, float, float]:
    """(mean, sample sd, half-width of the 95% t interval of the mean) of per-seed values; the sd and the
    half-width are nan for a single value."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        raise ValueError("no values")
    if v.size == 1:
        return float(v[0]), math.nan, math.nan
    sd = float(v.std(ddof=1))
    return float(v.mean()), sd, float(stats.t.ppf(0.975, v.size - 1) * sd / math.sqrt(v.size))


def _seeds_text(seeds: list[int]) -> str:
    if seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2:
        return f"{seeds[0]}–{seeds[-1]}"
    return ", ".join(map(str, seeds))


def _seed_command(preset: str, s: dict) -> str:
    return (f"torchhand eval msra14 {_DATA.format(scale=s['scale'])} --config {preset}.yaml --seeds "
            f"{','.join(map(str, s['seeds']))} --threads 1 --json docs/results/seeds-{preset}.json")


def _available(results: Path, presets=PRESETS) -> list[str]:
    found = [p for p in presets if list(results.glob(f"seeds-{p}.json")) + list(results.glob(f"seeds-{p}-*.json"))]
    if not found:
        raise FileNotFoundError(f"no seeds-*.json in {results}")
    return found


def _speed(results: Path) -> dict:
    """{preset: optimizer time per frame over paper.yaml's} from ``presets-speed.json``
    (``python benchmarks/bench_presets.py --json ...``), or {} when it is absent."""
    f = results / "presets-speed.json"
    return {k: v["ratio_to_paper"] for k, v in _load(f)["presets"].items()} if f.exists() else {}


def table_presets(results: Path) -> str:
    speed = _speed(results)
    lines = [f"| preset | what it changes | tracking error (mm) | success (< {SUCCESS_MM:g} mm) | seeds | "
             "optimizer time per frame |", "|---|---|---|---|---|---|"]
    for p in _available(results):
        s = seed_runs(results, p)
        m, _, ci = mean_ci(s["error_mm"])
        t = f"{speed[p]:.2f}× paper" if p in speed else "–"
        lines.append(f"| `{p}.yaml` | {PRESET_NOTES.get(p, '')} | {m:.1f} ± {ci:.1f} | "
                     f"{100 * np.mean(s['success']):.1f}% | {len(s['seeds'])} | {t} |")
    return "\n".join(lines) + "\n"


def table_speed(results: Path) -> str:
    f = results / "presets-speed.json"
    if not f.exists():
        raise FileNotFoundError(f"no presets-speed.json in {results}")
    r = _load(f)
    lines = [f"{r['cpu']}, torch {r['torch']}, {r['threads']} thread(s), {r['rounds']} alternating rounds, load "
             f"average {r['load_average'][0]:.1f} → {r['load_average'][1]:.1f}.", "",
             "| preset | optimizer ms per frame (median) | × paper.yaml (median of rounds) |", "|---|---|---|"]
    lines += [f"| `{k}.yaml` | {v['median_ms']:.1f} | {v['ratio_to_paper']:.2f} |" for k, v in r["presets"].items()]
    cmd = (f"python benchmarks/bench_presets.py --rounds {r['rounds']} --threads {r['threads']} "
           f"--json docs/results/presets-speed.json")
    return "\n".join(lines) + "\n\n```\n" + cmd + "\n```\n"


def paired_difference(a: dict, b: dict) -> tuple[float, float, int]:
    """Mean of b - a over the seeds both ran (two ``seed_runs`` results), the half-width of its 95% t
    interval, and how many seeds were paired."""
    ea, eb = dict(zip(a["seeds"], a["error_mm"])), dict(zip(b["seeds"], b["error_mm"]))
    common = sorted(set(ea) & set(eb))
    if len(common) < 2:
        raise ValueError(f"need two common seeds to pair, got {common}")
    m, _, ci = mean_ci([eb[s] - ea[s] for s in common])
    return m, ci, len(common)


def table_seeds(results: Path) -> str:
    lines = ["| preset | seeds | mean error per seed (mm) | mean | sd | 95% CI of the mean | S | FPS | "
             "− paper.yaml, paired by seed |", "|---|---|---|---|---|---|---|---|---|"]
    cmds = []
    found = _available(results)
    ref = seed_runs(results, "paper") if "paper" in found else None
    for p in found:
        s = seed_runs(results, p)
        m, sd, ci = mean_ci(s["error_mm"])
        per = ", ".join(f"{e:.2f}" for e in s["error_mm"])
        diff = "–"
        if ref is not None and p != "paper":
            d, dci, n = paired_difference(ref, s)
            diff = f"{d:+.2f} ({d - dci:+.2f} to {d + dci:+.2f}, {n} seeds)"
        lines.append(f"| `{p}.yaml` | {_seeds_text(s['seeds'])} | {per} | **{m:.2f}** | {sd:.2f} | "
                     f"{m - ci:.2f}–{m + ci:.2f} | {100 * np.mean(s['success']):.1f}% | {np.median(s['fps']):.1f} | "
                     f"{diff} |")
        cmds.append(_seed_command(p, s))
    return "\n".join(lines) + "\n\n```\n" + "\n".join(cmds) + "\n```\n"


def _table2_files(results: Path) -> list[tuple[float, dict]]:
    """[(scale, {row: run_tracking result})], largest scale first; files of one scale (``table2-s1.1.json``,
    ``table2-s1.1-forth.json``) are merged, and a row in two of them must hold the same error."""
    files = sorted(results.glob("table2-s*.json"))
    if not files:
        raise FileNotFoundError(f"no table2-s*.json in {results}")
    by_scale: dict = {}
    for f in files:
        for k, r in _load(f)["rows"].items():
            rows = by_scale.setdefault(r["scale"], {})
            if k in rows and rows[k]["mean_error_mm"] != r["mean_error_mm"]:
                raise ValueError(f"{f}: row {k} at scale {r['scale']} differs from another file's")
            rows[k] = r
    return sorted(by_scale.items(), key=lambda t: -t[0])


def table_table2(results: Path) -> str:
    scales = _table2_files(results)
    names = []
    for _, rows in scales:
        names += [k for k in rows if k not in names]
    head = "| row | " + " | ".join(f"scale {s:g}: E (mm) | S" for s, _ in scales) + " | paper, subject 1 (mm) |"
    lines = [head, "|---|" + "---|---|" * len(scales) + "---|"]
    for k in names:
        cells = []
        for _, rows in scales:
            r = rows.get(k)
            cells.append("– | –" if r is None else
                         f"{r['mean_error_mm']:.1f} ± {r['ci95_mm']:.1f} | {100 * r['success_rate']:.1f}%")
        paper = PAPER_SUBJECT1.get(k)
        lines.append(f"| {k} | " + " | ".join(cells) + f" | {'–' if paper is None else f'{paper:.1f}'} |")
    cmds = [f"torchhand eval table2 {_DATA.format(scale=_scale_of(f))} --threads 1"
            f"{_methods_of(f)} --json docs/results/{f.name}" for f in sorted(results.glob("table2-s*.json"))]
    return "\n".join(lines) + "\n\n```\n" + "\n".join(cmds) + "\n```\n"


def _scale_of(f: Path) -> float:
    return next(iter(_load(f)["rows"].values()))["scale"]


def _methods_of(f: Path) -> str:
    """The ``--methods`` a table2 file was written with, or "" for the default three."""
    methods = list(dict.fromkeys(k.rstrip("*") for k in _load(f)["rows"]))
    return "" if methods == list(ROWS) else f" --methods {','.join(methods)}"


def table_table2_summary(results: Path) -> str:
    scale, rows = _table2_files(results)[0]
    lines = [f"| row (scale {scale:g}) | ours: E (mm) | S | paper, subject 1: E (mm) |", "|---|---|---|---|"]
    for k, r in rows.items():
        paper = PAPER_SUBJECT1.get(k)
        lines.append(f"| {k} | {r['mean_error_mm']:.1f} | {100 * r['success_rate']:.1f}% | "
                     f"{'–' if paper is None else f'{paper:.1f}'} |")
    return "\n".join(lines) + "\n"


def _table1(results: Path) -> dict:
    f = results / "table1.json"
    if not f.exists():
        raise FileNotFoundError(f"no table1.json in {results}")
    return _load(f)


def _table1_command(r: dict) -> str:
    a, b, c = r["frames"]
    return (f"torchhand eval single-frame out/data_s1.1 --frames {a}:{b}:{c} --inits {r['inits_per_level']} "
            f"--compile --threads 1 --json docs/results/table1.json")


def table_table1(results: Path) -> str:
    from .single_frame import markdown_table

    r = _table1(results)
    a, b, c = r["frames"]
    n = len(range(a, b, c))
    note = (f"{n} frames × {r['inits_per_level']} initial poses per level = {n * r['inits_per_level']} runs "
            f"per cell, {r['generations']} generations; ours ± 95% CI beside the paper's synthetic numbers.")
    return note + "\n\n" + markdown_table(r) + "\n```\n" + _table1_command(r) + "\n```\n"


def table_table1_summary(results: Path) -> str:
    r = _table1(results)["results"]
    lines = ["| method | " + " | ".join(f"E_init {lv} mm: ours / paper" for lv in LEVEL_NAMES) + " |",
             "|---|" + "---|" * len(LEVEL_NAMES)]
    for m, levels in r.items():
        cells = [f"{levels[lv]['mean_error_mm']:.1f} / {PAPER_SYN[m][i][0]:.1f}" for i, lv in enumerate(LEVEL_NAMES)]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_onefr(results: Path) -> str:
    lines = ["| preset | E from the previous truth (mm) | S | started at the truth (mm) |", "|---|---|---|---|"]
    cmds = []
    for p in PRESETS:
        f = results / f"onefr-{p}.json"
        if not f.exists():
            continue
        r = _load(f)
        lines.append(f"| `{p}.yaml` | {r['mean_error_mm']:.2f} | {100 * r['success_rate']:.1f}% | "
                     f"{r['floor_error_mm']:.2f} |")
        cmds.append(f"torchhand eval msra14 {_DATA.format(scale=r['scale'])} --config {p}.yaml --protocol one-frame "
                    f"--threads 1 --json docs/results/onefr-{p}.json")
    if not cmds:
        raise FileNotFoundError(f"no onefr-*.json in {results}")
    return "\n".join(lines) + "\n\n```\n" + "\n".join(cmds) + "\n```\n"


TABLES = {"presets": table_presets, "speed": table_speed, "seeds": table_seeds, "table2": table_table2,
          "table2-summary": table_table2_summary, "table1": table_table1, "table1-summary": table_table1_summary,
          "onefr": table_onefr}


def render(text: str, results: Path) -> str:
    """``text`` with every ``<!-- results:NAME -->`` block's body replaced by table NAME."""
    opened = text.count("<!-- results:")
    blocks = list(_BLOCK.finditer(text))
    if len(blocks) != opened or text.count("<!-- /results -->") != opened:
        raise ValueError(f"unbalanced result blocks: {opened} opened, {text.count('<!-- /results -->')} closed")
    for b in blocks:
        if b["name"] not in TABLES:
            raise ValueError(f"unknown table {b['name']!r}; choose from {', '.join(TABLES)}")
    return _BLOCK.sub(lambda b: b.group(1) + TABLES[b["name"]](results) + b.group(4), text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m torchhand.eval.report", description=__doc__.split("\n")[0])
    p.add_argument("files", nargs="+", help="Markdown files whose result blocks to regenerate in place")
    p.add_argument("--results", default="docs/results", help="directory of the evaluation JSON files")
    p.add_argument("--check", action="store_true", help="fail if a file is not up to date instead of writing it")
    a = p.parse_args(argv)
    stale = []
    for f in map(Path, a.files):
        old = f.read_text()
        new = render(old, Path(a.results))
        if new != old:
            stale.append(str(f))
            if not a.check:
                f.write_text(new)
    if a.check and stale:
        print("out of date: " + ", ".join(stale))
        return 1
    print(("up to date: " if a.check else "rendered: ") + ", ".join(a.files))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
