"""Reproduction report: ``report.md`` and a self-contained ``report.html``.

Per experiment: description, status and time, the assumptions it states, a
table "quantity | thesis | jilmpc | note" built from its ``ThesisValue`` rows
(``registry.lookup`` into the results), its configuration and its figures
(the PNG files its summary lists; linked in the Markdown, base64-embedded in
the HTML). Not an experiment module (the leading underscore).
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .registry import Experiment, lookup

_NUM = re.compile(r"^\s*[-+−]?\d+(\.(\d+))?\s*$")


def _decimals(thesis: str) -> int | None:
    m = _NUM.match(thesis)
    if not m:
        return None
    return len(m.group(2)) if m.group(2) else 0


def fmt_value(value: Any, thesis: str = "") -> str:
    """Format a jilmpc value like the thesis prints its number (same decimals when numeric)."""
    if value is None:
        return "— (missing)"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, (int, float)):
        v = float(value)
        if not math.isfinite(v):
            return str(v)
        d = _decimals(thesis)
        if d is not None and (abs(v) >= 10 ** (-d) or v == 0):
            return f"{v:.{d}f}"
        return f"{v:.5g}"
    if isinstance(value, (list, tuple)):
        items = [fmt_value(v, thesis) for v in value[:8]]
        return "[" + ", ".join(items) + (", …" if len(value) > 8 else "") + "]"
    if isinstance(value, dict):
        return json.dumps(value)[:120]
    return str(value)


def thesis_rows(exp: Experiment, results: dict | None) -> list[tuple[str, str, str, str]]:
    """(quantity, thesis, jilmpc, note) for every ThesisValue of ``exp``."""
    rows = []
    for tv in exp.thesis:
        val = None if results is None else lookup(results, tv.key)
        rows.append((tv.quantity, tv.thesis, fmt_value(val, tv.thesis), tv.note))
    return rows


def _figures(out_root: Path, name: str, summary: dict | None) -> list[Path]:
    """The PNG figures the run wrote (listed in its summary), that exist."""
    files = [] if summary is None else summary.get("figures", [])
    paths = (out_root / name / f for f in files if f.endswith(".png"))
    return [p for p in paths if p.is_file()]


def _status(entry: dict) -> str:
    """"ok", "ok, n unsolved steps" (closed-loop failures in its summary) or "FAILED"."""
    if entry["error"] is not None:
        return "FAILED"
    n_bad = ((entry["summary"] or {}).get("failures") or {}).get("count", 0)
    return f"ok, {n_bad} unsolved steps" if n_bad else "ok"


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def write_report(out_root: str | Path, entries: Sequence[dict], *, quick: bool,
                 elapsed_s: float) -> tuple[Path, Path]:
    """Write ``out_root/report.md`` and ``out_root/report.html``; return their paths.

    entries: one dict per experiment, ``{"experiment": Experiment, "summary":
    summary dict or None, "error": message or None, "elapsed_s": float}``.
    """
    import jilmpc

    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    stamp = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    n_ok = sum(e["error"] is None for e in entries)
    title = "jilmpc reproduction report"
    head = (f"jilmpc {jilmpc.__version__}, {stamp}, {'quick' if quick else 'full'} run, "
            f"{n_ok}/{len(entries)} experiments succeeded in {elapsed_s:.1f} s.")

    md = [f"# {title}", "", head, "", "| experiment | status | time (s) | description |",
          "|---|---|---|---|"]
    for e in entries:
        exp = e["experiment"]
        status = _status(e)
        md.append(f"| [{exp.name}](#{exp.name}) | {status} | {e['elapsed_s']:.1f} | "
                  f"{_md_cell(exp.description)} |")
    md.append("")

    body = [f"<h1>{html.escape(title)}</h1>", f"<p>{html.escape(head)}</p>",
            "<table><tr><th>experiment</th><th>status</th><th>time (s)</th>"
            "<th>description</th></tr>"]
    for e in entries:
        exp = e["experiment"]
        status = _status(e)
        cls = "ok" if status == "ok" else "fail"
        body.append(f"<tr><td><a href='#{html.escape(exp.name)}'>{html.escape(exp.name)}</a></td>"
                    f"<td class='{cls}'>{status}</td><td>{e['elapsed_s']:.1f}</td>"
                    f"<td>{html.escape(exp.description)}</td></tr>")
    body.append("</table>")

    for e in entries:
        exp, summary, err = e["experiment"], e["summary"], e["error"]
        results = None if summary is None else summary.get("results")
        md += [f"## {exp.name}", "", exp.description, ""]
        body += [f"<h2 id='{html.escape(exp.name)}'>{html.escape(exp.name)}</h2>",
                 f"<p>{html.escape(exp.description)}</p>"]
        if err is not None:
            md += [f"**Failed:** `{_md_cell(err)}`", ""]
            body.append(f"<p class='fail'><b>Failed:</b> <code>{html.escape(err)}</code></p>")
        if exp.assumptions:
            md += ["**Assumptions**", ""] + [f"- {a}" for a in exp.assumptions] + [""]
            body.append("<p><b>Assumptions</b></p><ul>"
                        + "".join(f"<li>{html.escape(a)}</li>" for a in exp.assumptions)
                        + "</ul>")
        rows = thesis_rows(exp, results)
        if rows:
            md += ["| quantity | thesis | jilmpc | note |", "|---|---|---|---|"]
            md += [f"| {' | '.join(_md_cell(c) for c in r)} |" for r in rows]
            md.append("")
            body.append("<table><tr><th>quantity</th><th>thesis</th><th>jilmpc</th>"
                        "<th>note</th></tr>"
                        + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r)
                                  + "</tr>" for r in rows)
                        + "</table>")
        if summary is not None:
            cfg = json.dumps(summary.get("config", {}))
            md += [f"Configuration: `{_md_cell(cfg)}` — {summary.get('elapsed_s', 0.0):.1f} s", ""]
            body.append(f"<p class='cfg'>Configuration: <code>{html.escape(cfg)}</code> — "
                        f"{summary.get('elapsed_s', 0.0):.1f} s</p>")
        for fig in _figures(out_root, exp.name, summary):
            rel = fig.relative_to(out_root).as_posix()
            md += [f"![{exp.name}: {fig.stem}]({rel})", ""]
            data = base64.b64encode(fig.read_bytes()).decode("ascii")
            body.append(f"<figure><img alt='{html.escape(fig.stem)}' "
                        f"src='data:image/png;base64,{data}'/><figcaption>"
                        f"{html.escape(fig.stem)}</figcaption></figure>")

    md_path = out_root / "report.md"
    md_path.write_text("\n".join(md) + "\n")
    style = ("body{font-family:system-ui,sans-serif;max-width:60em;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;"
             "padding:0.2em 0.5em;text-align:left}th{background:#f3f3f3}.ok{color:#060}"
             ".fail{color:#b00}img{max-width:100%}figure{margin:0.5em 0}"
             "figcaption{font-size:0.85em;color:#555}.cfg{font-size:0.85em}")
    page = ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>"
            f"{html.escape(title)}</title><style>{style}</style></head><body>"
            + "\n".join(body) + "</body></html>\n")
    html_path = out_root / "report.html"
    html_path.write_text(page)
    return md_path, html_path
