"""report.md: the document as GitHub-flavoured Markdown; figures linked as PNG files beside it."""

from __future__ import annotations

from pathlib import Path

from .document import Bullets, Code, Document, Figure, Heading, Para, Table, Verdict


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def mark_text(mark: str) -> str:
    """A verdict mark as the Markdown report writes it: PASS, WARN, FAIL, or '-' (no bound)."""
    return mark.upper() if mark else "-"


def render_markdown(doc: Document, base: Path) -> str:
    """Markdown text of ``doc``; figure paths are written relative to ``base`` (the run folder)."""
    out: list[str] = [f"# {doc.title}", ""]
    for b in doc.blocks:
        if isinstance(b, Heading):
            out += [f"{'#' * (b.level + 1)} {b.text}", ""]
        elif isinstance(b, Para):
            out += [b.text, ""]
        elif isinstance(b, Bullets):
            out += [f"- {item}" for item in b.items] + [""]
        elif isinstance(b, Table):
            out.append("| " + " | ".join(_cell(h) for h in b.headers) + " |")
            out.append("|" + "|".join("---" for _ in b.headers) + "|")
            out += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in b.rows]
            out.append("")
        elif isinstance(b, Verdict):
            out += [f"**{mark_text(b.overall)}**: {b.headline}", ""]
            out.append("| mark | item | this run | bound |")
            out.append("|---|---|---|---|")
            out += [f"| {mark_text(r.mark)} | {_cell(r.item)} | {_cell(r.value)} | {_cell(r.bound) or '-'} |"
                    for r in b.rows]
            out.append("")
        elif isinstance(b, Code):
            out += ["```", b.text.rstrip("\n"), "```", ""]
        elif isinstance(b, Figure):
            try:
                rel = b.path.relative_to(base)
            except ValueError:
                rel = b.path
            out += [f"![{b.caption}]({rel.as_posix()})", "", f"*{b.caption}*", ""]
    return "\n".join(out)
