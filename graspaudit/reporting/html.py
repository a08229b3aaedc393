"""One self-contained HTML page for people: the verdict, provenance, each check's conditions,
metrics and pictures.

Nothing is fetched: the CSS is inline and pictures are PNG ``data:`` URIs, so the file can be
mailed or archived as CI evidence and still show everything. It is the only reporter that
shows :class:`~graspaudit.results.Picture`\\ s.
"""

from __future__ import annotations

import base64
import html
from typing import IO, Any

from graspaudit.reporting import actual_text, json_text, run_problem, slug
from graspaudit.results import CheckResult, Picture, Report, Status

COLOUR = {Status.PASS: "#1a7f37", Status.WARN: "#9a6700", Status.FAIL: "#cf222e", Status.ERROR: "#8250df"}

CSS = """
body { font-family: system-ui, sans-serif; margin: 2rem auto; max-width: 72rem; padding: 0 1rem;
       color: #1f2328; line-height: 1.4; }
h1 { margin-bottom: 0.2rem; }
table { border-collapse: collapse; margin: 0.5rem 0 1rem; }
th, td { border: 1px solid #d0d7de; padding: 0.25rem 0.6rem; text-align: left; vertical-align: top; }
th { background: #f6f8fa; }
td.value { font-family: ui-monospace, monospace; word-break: break-all; }
pre { background: #f6f8fa; padding: 0.6rem; overflow-x: auto; font-size: 0.85rem; }
section.check { border-top: 2px solid #d0d7de; margin-top: 1.5rem; }
.status { font-weight: bold; color: #fff; padding: 0.05rem 0.45rem; border-radius: 0.3rem; }
.verdict { font-size: 1.6rem; }
.error { color: #8250df; font-weight: bold; }
figure { display: inline-block; margin: 0 1rem 1rem 0; }
figure img { min-width: 12rem; max-width: 32rem; image-rendering: pixelated; border: 1px solid #d0d7de; }
figcaption { font-size: 0.9rem; max-width: 32rem; }
""" + "".join(f".s-{s.value} {{ background: {c}; }}\n" for s, c in COLOUR.items())


def write_html(report: Report, stream: IO[str]) -> None:
    """Write ``report`` as one HTML page (ASCII, non-ASCII as character references)."""
    stream.write(html_page(report))


def html_page(report: Report) -> str:
    """The HTML page of ``report``."""
    data = report.to_dict()
    verdict = report.verdict
    parts = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             f"<title>graspaudit report: {_e(verdict.value)} - {_e(report.command)}</title>",
             f"<style>{CSS}</style>", "</head>", "<body>", "<header>",
             "<h1>graspaudit audit report</h1>",
             f'<p class="verdict">verdict: {_badge(verdict)} (exit code {int(report.exit_code)})</p>',
             _provenance(report, data), "</header>", _summary(report)]
    for index, (check, check_data) in enumerate(zip(report.checks, data["checks"])):
        parts.append(_check_section(index, check, check_data))
    parts += ["</body>", "</html>", ""]
    # character references for non-ASCII, so the page reads the same whatever encoding
    # the stream was opened with
    return "\n".join(parts).encode("ascii", "xmlcharrefreplace").decode("ascii")


def _provenance(report: Report, data: dict[str, Any]) -> str:
    tool = data["tool"]
    rows = [("tool", f"graspaudit {tool['version']} (Python {tool['python']}, torch {tool['torch']})"),
            ("command", report.command), ("created", report.created),
            ("seed", "none" if report.seed is None else str(report.seed))]
    for name, value in sorted(data["inputs"].items()):
        if isinstance(value, dict):
            for key in ("path", "sha256", "format", "kind"):
                if value.get(key) is not None:
                    rows.append((f"{name} {key}", str(value[key])))
    out = [_table(("", ""), rows, head=False)]
    plugins = [(p["name"], p["version"] or "?", "built-in" if p["builtin"] else "installed") for p in data["plugins"]]
    out.append(_details("plugins", _table(("plugin", "version", "kind"), plugins)))
    out.append(_details("inputs (JSON)", _pre(data["inputs"])))
    out.append("<h2>effective config</h2>" + _pre(data["config"]))
    return "\n".join(out)


def _summary(report: Report) -> str:
    rows = []
    for index, check in enumerate(report.checks):
        link = f'<a href="#{_anchor(index, check)}">{_e(check.check)}</a>'
        rows.append([link, _badge(check.status), _e(str(len(check.conditions))),
                     _e("-" if check.duration_s is None else f"{check.duration_s:g} s")])
    return "<h2>checks</h2>\n" + _table(("check", "status", "conditions", "time"), rows, escape=False)


def _check_section(index: int, check: CheckResult, check_data: dict[str, Any]) -> str:
    out = [f'<section class="check" id="{_anchor(index, check)}">',
           f"<h2>{_e(check.check)} {_badge(check.status)}</h2>",
           f"<p>{_e(check.description)} (check version {_e(check.version)})</p>"]
    problem = run_problem(check)
    if problem is not None:
        why = f"the check could not run: {check.error}" if check.error is not None else problem
        out.append(f'<p class="error">ERROR: {_e(why)}</p>')
    if check.conditions:
        rows = [[_e(c.name), "yes" if c.required else "no", f'<span class="value">{_e(actual_text(c))}</span>',
                 _e(c.expected), _badge(c.status) + (f" {_e(c.message)}" if c.message else "")]
                for c in check.conditions]
        out.append(_table(("condition", "required", "actual", "expected", "result"), rows, escape=False))
    out.append(_details("metrics", _pre(check_data["metrics"])))
    if check_data["evidence"]:
        out.append(_details("evidence", _pre(check_data["evidence"])))
    out += [_figure(p) for p in check.pictures]
    out.append("</section>")
    return "\n".join(out)


def _figure(picture: Picture) -> str:
    caption = _e(picture.title) + (f": {_e(picture.caption)}" if picture.caption else "")
    try:
        uri = png_data_uri(picture.image)
    except (ValueError, TypeError) as exc:  # a bad picture must not cost the whole report
        return f'<figure><p class="error">picture could not be shown: {_e(str(exc))}</p>' \
               f"<figcaption>{caption}</figcaption></figure>"
    return f'<figure><img src="{uri}" alt="{_e(picture.title)}"><figcaption>{caption}</figcaption></figure>'


def png_data_uri(image: Any) -> str:
    """An RGB (H x W x 3), RGBA or grey (H x W) uint8 array as a ``data:image/png;base64`` URI."""
    import cv2
    import numpy as np

    pixels = np.asarray(image)
    if pixels.dtype != np.uint8:
        raise ValueError(f"a picture must be uint8, not {pixels.dtype}")
    if pixels.ndim == 3 and pixels.shape[2] == 3:
        pixels = cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)
    elif pixels.ndim == 3 and pixels.shape[2] == 4:
        pixels = cv2.cvtColor(pixels, cv2.COLOR_RGBA2BGRA)
    elif pixels.ndim != 2:
        raise ValueError(f"a picture must be H x W, H x W x 3 or H x W x 4, not {pixels.shape}")
    ok, png = cv2.imencode(".png", np.ascontiguousarray(pixels))
    if not ok:
        raise ValueError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(png.tobytes()).decode("ascii")


def _anchor(index: int, check: CheckResult) -> str:
    return f"check-{index + 1}-{slug(check.check)}"


def _badge(status: Status) -> str:
    return f'<span class="status s-{status.value}">{status.value}</span>'


def _table(columns: tuple[str, ...], rows: list, *, escape: bool = True, head: bool = True) -> str:
    """A table; ``escape=False`` when the cells are HTML already (escaped where they hold text)."""
    out = ["<table>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{_e(c)}</th>" for c in columns) + "</tr>")
    for row in rows:
        cells = [_e(cell) if escape else cell for cell in row]
        if head:
            out.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
        else:  # a key/value table: the first cell names the row
            out.append(f"<tr><th>{cells[0]}</th>" + "".join(f'<td class="value">{c}</td>' for c in cells[1:]) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _details(summary: str, body: str) -> str:
    return f"<details><summary>{_e(summary)}</summary>\n{body}\n</details>"


def _pre(value: Any) -> str:
    return f"<pre>{_e(json_text(value))}</pre>"


def _e(text: str) -> str:
    return html.escape(str(text), quote=True)
