"""``RUNDIR/report.html``: one self-contained page per run (plots inline as data URIs, no script, no network)."""

from __future__ import annotations

import base64
import html
from collections import Counter
from pathlib import Path

from mrslam.io.atomic import write_text_atomic

_STYLE = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
h1{font-size:1.5em}h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}img{max-width:100%;border:1px solid #ddd}
.warn{background:#fff3cd;padding:.5em;border:1px solid #e0c36a}.ok{color:#176b2c}.bad{color:#a00}"""


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 1000 else f"{v:.0f}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return "" if v is None else str(v)


def _table(rows: list[list], head: list[str]) -> str:
    h = "".join(f"<th>{html.escape(str(x))}</th>" for x in head)
    b = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(x))}</td>" for x in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{b}</table>"


def _image(path: Path, alt: str) -> str:
    if not path.is_file():
        return f"<p>({html.escape(alt)}: not written)</p>"
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def report_html(out: Path, rep: dict, rows: list[dict] = ()) -> str:
    """The page of a run directory ``out`` from its report (``report.json``'s content) and closure rows."""
    out = Path(out)
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>mrslam run {html.escape(out.name)}"
             f"</title><style>{_STYLE}</style></head><body>",
             f"<h1>mrslam run: sequence {html.escape(str(rep.get('sequence')))}, {rep.get('robots')} robots, "
             f"scheme {html.escape(str(rep.get('scheme')))}</h1>"]
    if rep.get("interrupted"):
        parts.append("<p class='warn'>This run was interrupted: its results are partial.</p>")
    spans = ", ".join(f"{a}:{b}" for a, b in rep.get("parts") or [])
    summary = [["robots", rep.get("robots")], ["parts (frames)", spans], ["frames", rep.get("frames")],
               ["keyframes", rep.get("keyframes")], ["trial / seed", f"{rep.get('trial')} / {rep.get('seed')}"],
               ["wall time [s]", rep.get("wall_s")], ["fleet frames/s", rep.get("fleet_fps")],
               ["monocular robots", rep.get("monocular_robots") or "none"]]
    if rep.get("headline"):
        parts.append(f"<p><b>{html.escape(str(rep['headline']))}</b></p>")
    parts += ["<h2>Summary</h2>", _table(summary, ["", "value"])]
    segs = rep.get("segments") or []
    if segs:
        parts += ["<h2>VO segments (a tracking loss starts a new one)</h2>",
                  _table([[s["robot"], s["segment"], f"{s['frames'][0]}-{s['frames'][1]}", s["tracked_frames"],
                           s["keyframes"], "yes" if s["aligned"] else "NO", s["component"]] for s in segs],
                         ["robot", "segment", "frames", "tracked", "keyframes", "aligned", "component"])]
    parts += _network_sections(rep, rows) + _accuracy_and_after(out, rep)
    parts.append("</body></html>")
    return "\n".join(parts)


def _network_sections(rep: dict, rows) -> list[str]:
    """The page's sections on the schemes: bytes per add-query, the centralized reference, closures."""
    parts = []
    schemes = rep.get("schemes", {})
    types = sorted({t for s in schemes.values() for t in s.get("bytes_per_query", {}) if t != "total"})
    if schemes:
        parts += ["<h2>Bytes per add-query, by message type [kB]</h2>",
                  _table([[s, *[v["bytes_per_query"].get(t, 0) / 1e3 for t in types],
                           v["bytes_per_query"].get("total", 0) / 1e3, v.get("verified_matches")]
                          for s, v in schemes.items()], ["scheme", *types, "total", "verified matches"])]
    if "relative_recall" in rep:
        parts += ["<h2>Against the centralized reference</h2>",
                  _table([["relative recall", rep["relative_recall"]],
                          ["relative precision", rep.get("relative_precision")],
                          ["reference matches", rep.get("reference_matches")]], ["", "value"])]
    cl = rep.get("closures", {})
    pairs = Counter(tuple(sorted((r["query_robot"], r["candidate_robot"]))) for r in rows
                    if r.get("status") == "accepted")
    parts += ["<h2>Closures</h2>",
              _table([[k, v] for k, v in cl.items() if not isinstance(v, (dict, list))], ["", "count"])]
    if pairs:
        parts.append(_table([[f"{a} - {b}", n] for (a, b), n in sorted(pairs.items())],
                            ["robot pair", "accepted closures"]))
    return parts


def _accuracy_and_after(out: Path, rep: dict) -> list[str]:
    """The page's sections from the accuracy on: accuracy, plots, VO, faults, warnings."""
    parts = []
    acc = rep.get("accuracy") or {}
    if acc:
        flat = [[k, v] for k, v in acc.items() if isinstance(v, (int, float))]
        flat += [[f"{k}: {k2}", v2] for k, v in acc.items() if isinstance(v, dict)
                 for k2, v2 in v.items() if isinstance(v2, (int, float))]
        parts += ["<h2>Accuracy (ATE against ground truth, before and after alignment)</h2>",
                  _table(flat, ["", "value"])]
    parts += ["<h2>Trajectories</h2>", _image(out / "plots" / "trajectories.png", "trajectories"),
              "<h2>Data per add-query</h2>", _image(out / "plots" / "bytes_per_query.png", "bytes per add-query")]
    vo = rep.get("vo") or {}
    keys = ["frames", "keyframes", "fps", "ate_rmse_m", "t_rel_pct", "tracking_losses"]
    if vo:
        parts += ["<h2>Visual odometry per robot</h2>",
                  _table([[r, *[(v or {}).get(k) for k in keys]]
                          for r, v in sorted(vo.items(), key=lambda x: int(x[0]))], ["robot", *keys])]
    f = rep.get("faults") or {}
    parts += ["<h2>Faults</h2>",
              _table([["killed", f.get("killed")], ["dead robots", rep.get("dead_robots")],
                      ["drop rate", f.get("drop_rate")], ["delay [ms]", f.get("delay_ms")],
                      ["retries", f.get("retries")], ["queries affected", f.get("queries_affected")],
                      ["query timeouts", rep.get("query_timeouts")], ["handler errors", f.get("handler_errors")]],
                     ["", "value"])]
    warns = rep.get("warnings") or []
    parts.append("<h2>Warnings</h2>" + ("".join(f"<p class='warn'>{html.escape(str(w))}</p>" for w in warns)
                                        if warns else "<p class='ok'>none</p>"))
    return parts


PROTOCOL_FIGURES = (("fig1_bytes_per_query.png", "Fig. 1: bytes per add-query"),
                    ("fig7_relative_recall.png", "Fig. 7: relative recall"),
                    ("fig8_subroutine_times.png", "Fig. 8: subroutine times"),
                    ("fig9_estimated_time.png", "Fig. 9: estimated overall time"),
                    ("fig_memory_per_robot.png", "index memory per robot"))


def protocol_html(out: Path, report_md: str) -> str:
    """The page of a ``mrslam bench protocol`` directory: its report.md (tables, the paper's figures beside
    ours) rendered by Python-Markdown, then every figure inline."""
    import markdown

    out = Path(out)
    body = markdown.markdown(report_md, extensions=["tables"], output_format="html")
    figs = "".join(f"<h2>{html.escape(title)}</h2>{_image(out / name, title)}" for name, title in PROTOCOL_FIGURES)
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>mrslam protocol {html.escape(out.name)}"
            f"</title><style>{_STYLE}</style></head><body>\n{body}\n<h1>Figures</h1>{figs}</body></html>")


def write_report_html(out: Path, rep: dict, rows: list[dict] = ()) -> Path:
    p = Path(out) / "report.html"
    write_text_atomic(p, report_html(out, rep, rows))
    return p
