"""Reports: ``report.md`` beside its PNGs and a self-contained ``report.html`` (images
embedded as base64), from tables, figures and text sections."""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from pathlib import Path

from dynmap.io.atomic import atomic_write_text


@dataclass
class Table:
    """A table: ``columns`` names and ``rows`` of cells (numbers are formatted with
    ``formats`` per column, e.g. ``"{:.2f}"``)."""

    columns: list[str]
    rows: list[list]
    formats: dict[str, str] = field(default_factory=dict)
    caption: str = ""

    def cells(self) -> list[list[str]]:
        out = []
        for row in self.rows:
            cells = []
            for name, value in zip(self.columns, row, strict=True):
                if value is None:
                    cells.append("–")
                elif isinstance(value, float) and name in self.formats:
                    cells.append(self.formats[name].format(value))
                elif isinstance(value, float):
                    cells.append(f"{value:.3g}")
                else:
                    cells.append(str(value))
            out.append(cells)
        return out

    def markdown(self) -> str:
        lines = ["| " + " | ".join(self.columns) + " |",
                 "| " + " | ".join("---" for _ in self.columns) + " |"]
        lines += ["| " + " | ".join(c) + " |" for c in self.cells()]
        text = "\n".join(lines)
        return f"{text}\n\n{self.caption}\n" if self.caption else text + "\n"

    def html(self) -> str:
        head = "".join(f"<th>{html.escape(c)}</th>" for c in self.columns)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>"
                       for row in self.cells())
        cap = f"<caption>{html.escape(self.caption)}</caption>" if self.caption else ""
        return f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"

    def plain(self) -> str:
        """Fixed-width text for the terminal."""
        cells = [self.columns] + self.cells()
        widths = [max(len(r[i]) for r in cells) for i in range(len(self.columns))]
        lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
        lines.insert(1, "  ".join("-" * w for w in widths))
        return "\n".join(lines)


@dataclass
class Section:
    """A report section: a heading, paragraphs of markdown-ish text, tables, figures
    (paths relative to the report folder) and preformatted blocks."""

    title: str
    text: list[str] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list[tuple[str, str]] = field(default_factory=list)  # (relative path, caption)
    code: list[str] = field(default_factory=list)
    #: HTML: tables two by two in a row (markdown: one after the other)
    side_by_side: bool = False


def _inline_md_to_html(text: str) -> str:
    """Escape, then turn `code` and **bold** into HTML (all the markup reports use)."""
    out = html.escape(text)
    parts = out.split("`")
    out = "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))
    parts = out.split("**")
    return "".join(f"<b>{p}</b>" if i % 2 else p for i, p in enumerate(parts))


_CSS = """body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;
color:#222}table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;
padding:4px 10px;text-align:right}th{background:#f3f3f3}td:first-child,th:first-child{
text-align:left}img{max-width:100%;border:1px solid #ddd}figure{margin:1.5em 0}
figcaption{color:#555;font-size:90%}pre{background:#f6f6f6;padding:1em;overflow:auto;
font-size:85%}caption{caption-side:bottom;color:#555;font-size:90%;text-align:left}
.row{display:flex;gap:2em;flex-wrap:wrap;align-items:flex-start}.row table{flex:1 1 0}"""


def write_report(out_dir: str | Path, title: str, sections: list[Section],
                 stem: str = "report") -> tuple[Path, Path]:
    """Write ``<stem>.md`` (figures linked) and ``<stem>.html`` (figures embedded) into
    ``out_dir``; returns both paths."""
    out_dir = Path(out_dir)
    md = [f"# {title}", ""]
    body = [f"<h1>{html.escape(title)}</h1>"]
    for sec in sections:
        md += [f"## {sec.title}", ""]
        body.append(f"<h2>{html.escape(sec.title)}</h2>")
        for para in sec.text:
            md += [para, ""]
            body.append(f"<p>{_inline_md_to_html(para)}</p>")
        for table in sec.tables:
            md += [table.markdown(), ""]
        if sec.side_by_side:
            for k in range(0, len(sec.tables), 2):
                body.append('<div class="row">' + "".join(
                    t.html() for t in sec.tables[k:k + 2]) + "</div>")
        else:
            body.extend(t.html() for t in sec.tables)
        for rel, caption in sec.figures:
            md += [f"![{caption}]({rel})", "", f"*{caption}*", ""]
            path = out_dir / rel
            if path.exists():
                data = base64.b64encode(path.read_bytes()).decode()
                body.append(f'<figure><img src="data:image/png;base64,{data}" '
                            f'alt="{html.escape(caption)}"><figcaption>'
                            f"{_inline_md_to_html(caption)}</figcaption></figure>")
        for block in sec.code:
            md += ["```", block.rstrip(), "```", ""]
            body.append(f"<pre>{html.escape(block)}</pre>")
    md_path = out_dir / f"{stem}.md"
    html_path = out_dir / f"{stem}.html"
    atomic_write_text(md_path, "\n".join(md))
    atomic_write_text(html_path, "<!doctype html><html><head><meta charset='utf-8'>"
                      f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
                      + "\n".join(body) + "</body></html>\n")
    return md_path, html_path
