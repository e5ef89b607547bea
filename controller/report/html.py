"""report.html: the document as one self-contained HTML file (figures embedded as base64 PNG)."""

from __future__ import annotations

import base64
import html
from pathlib import Path

from .document import Bullets, Code, Document, Figure, Heading, Para, Table, Verdict

_STYLE = """
body { font-family: system-ui, sans-serif; max-width: 60em; margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.92em; }
th, td { border: 1px solid #bbb; padding: 0.2em 0.55em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #eee; }
pre { background: #f6f6f6; padding: 0.6em; overflow-x: auto; font-size: 0.85em; }
figure { margin: 1em 0; } figcaption { font-style: italic; color: #555; }
img { max-width: 100%; }
.banner { font-size: 1.25em; padding: 0.5em 0.8em; border-radius: 0.3em; margin: 0.4em 0 0.6em;
           border-left: 0.5em solid #888; background: #f3f3f3; }
.banner.v-pass { border-color: #1a7f37; background: #e9f7ee; }
.banner.v-warn { border-color: #b76e00; background: #fff5e0; }
.banner.v-fail { border-color: #c62828; background: #fdeaea; }
table.verdict { width: 100%; font-size: 0.9em; }
table.verdict td, table.verdict th { text-align: left; vertical-align: top; }
table.verdict td.item { font-weight: 600; white-space: nowrap; }
table.verdict td.bound { color: #666; font-size: 0.88em; }
.mark { display: inline-block; min-width: 3.2em; text-align: center; font-weight: 700; font-size: 0.85em;
        padding: 0.05em 0.4em; border-radius: 0.25em; color: #fff; background: #999; }
.mark.m-pass { background: #1a7f37; } .mark.m-warn { background: #b76e00; } .mark.m-fail { background: #c62828; }
.mark.m-info { background: none; color: #999; }
"""


def _inline(text: str) -> str:
    """Escape, then render the two Markdown inline forms the sections use: `code` and **bold**."""
    parts = html.escape(str(text)).split("`")
    for i in range(1, len(parts), 2):
        parts[i] = f"<code>{parts[i]}</code>"
    s = "".join(parts)
    bold = s.split("**")
    for i in range(1, len(bold), 2):
        bold[i] = f"<strong>{bold[i]}</strong>"
    return "".join(bold)


def render_html(doc: Document) -> str:
    """A complete HTML page of ``doc``; every figure is read and embedded as a data URI."""
    out = ["<!DOCTYPE html>", "<html lang=\"en\"><head><meta charset=\"utf-8\">",
           f"<title>{html.escape(doc.title)}</title><style>{_STYLE}</style></head><body>",
           f"<h1>{html.escape(doc.title)}</h1>"]
    for b in doc.blocks:
        if isinstance(b, Heading):
            lvl = min(6, b.level + 1)
            anchor = html.escape(b.text.lower().replace(" ", "-"))
            out.append(f"<h{lvl} id=\"{anchor}\">{html.escape(b.text)}</h{lvl}>")
        elif isinstance(b, Para):
            out.append(f"<p>{_inline(b.text)}</p>")
        elif isinstance(b, Bullets):
            out.append("<ul>" + "".join(f"<li>{_inline(i)}</li>" for i in b.items) + "</ul>")
        elif isinstance(b, Table):
            head = "".join(f"<th>{_inline(h)}</th>" for h in b.headers)
            body = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in row) + "</tr>" for row in b.rows)
            out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        elif isinstance(b, Verdict):
            out.append(_verdict(b))
        elif isinstance(b, Code):
            out.append(f"<pre>{html.escape(b.text)}</pre>")
        elif isinstance(b, Figure):
            out.append(_figure(b.path, b.caption))
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def _mark(mark: str) -> str:
    cls = f"m-{mark}" if mark else "m-info"
    return f"<span class=\"mark {cls}\">{html.escape(mark.upper() if mark else '-')}</span>"


def _verdict(v: Verdict) -> str:
    """The verdict banner (the overall mark and the headline) and its table, marks coloured."""
    cls = f"v-{v.overall}" if v.overall else ""
    rows = "".join(f"<tr><td>{_mark(r.mark)}</td><td class=\"item\">{_inline(r.item)}</td>"
                   f"<td>{_inline(r.value)}</td><td class=\"bound\">{_inline(r.bound or '-')}</td></tr>"
                   for r in v.rows)
    return (f"<div class=\"banner {cls}\">{_mark(v.overall)} {_inline(v.headline)}</div>"
            "<table class=\"verdict\"><thead><tr><th>mark</th><th>item</th><th>this run</th><th>bound</th>"
            f"</tr></thead><tbody>{rows}</tbody></table>")


def _figure(path: Path, caption: str) -> str:
    try:
        data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    except OSError:
        return f"<p><em>figure {html.escape(str(path))} missing</em></p>"
    return (f"<figure><img alt=\"{html.escape(caption)}\" src=\"data:image/png;base64,{data}\">"
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")
