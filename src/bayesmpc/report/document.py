"""A document model and its two renderers: self-contained HTML and Markdown.

A document is a list of :data:`Block` s: headings, paragraphs, notes, bullet lists,
:class:`Table` s (cells already formatted, e.g. by :func:`fmt`) and :class:`Figure` s
(PNG files). :func:`render_html` embeds every figure as a base64 PNG, so the single
file can be mailed or archived; :func:`render_markdown` links the PNG files.
:func:`write_document` writes both atomically.

>>> from bayesmpc.report.document import Table, fmt, render_markdown
>>> blocks = [("h1", "Results"), ("table", Table("Runs", ["run", "cost"], [["0", fmt(1.2345)]]))]
>>> print(render_markdown(blocks, "."))
# Results
<BLANKLINE>
*Runs*
<BLANKLINE>
| run | cost |
|---|---|
| 0 | 1.23 |
<BLANKLINE>
"""

from __future__ import annotations

import base64
import html
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bayesmpc.io import atomic_write_text

CSS = """
:root { --fg: #1f2328; --muted: #57606a; --line: #d0d7de; --bg-alt: #f6f8fa;
        --accent: #0b5cad; }
* { box-sizing: border-box; }
body { margin: 0; color: var(--fg); background: #fff;
       font: 16px/1.55 -apple-system, "Segoe UI", "Helvetica Neue", Arial, sans-serif; }
main { max-width: 1000px; margin: 0 auto; padding: 2rem 1.5rem 4rem; }
h1 { font-size: 1.9rem; margin: 0 0 .2rem; }
h2 { font-size: 1.35rem; margin: 2.4rem 0 .6rem; padding-bottom: .25rem;
     border-bottom: 1px solid var(--line); }
h3 { font-size: 1.05rem; margin: 1.3rem 0 .3rem; }
p.meta { color: var(--muted); margin: 0 0 1.2rem; }
.note { background: #fff8c5; border: 1px solid #d4a72c; border-radius: 6px;
        padding: .6rem .9rem; }
ul { padding-left: 1.3rem; } li { margin: .25rem 0; }
table { border-collapse: collapse; margin: .35rem 0 1.2rem; font-size: .92rem;
        font-variant-numeric: tabular-nums; }
p.caption { color: var(--muted); font-size: .92rem; margin: 1.2rem 0 0; }
th, td { padding: .3rem .7rem; border-bottom: 1px solid var(--line); }
th { background: var(--bg-alt); text-align: left; font-weight: 600; }
td.num, th.num { text-align: right; }
td { white-space: nowrap; }
tbody tr:nth-child(even) { background: #fbfcfd; }
figure { margin: 1.2rem 0 2rem; }
figure img { max-width: 100%; height: auto; border: 1px solid var(--line); border-radius: 4px; }
figcaption { color: var(--muted); font-size: .92rem; margin-top: .35rem; }
code { font-family: ui-monospace, SFMono-Regular, Menlo, monospace; font-size: .88em;
       background: var(--bg-alt); padding: .05rem .25rem; border-radius: 3px; }
"""


# -- document model ---------------------------------------------------------------------------
@dataclass
class Table:
    """A table of a report document: its caption, header cells and rows of cells.

    Cells are text, already formatted (e.g. by :func:`fmt`); ``numeric[i]`` right-aligns
    column ``i`` (columns beyond ``numeric`` are left-aligned).

    Example
    -------
    >>> from bayesmpc import Table, fmt
    >>> t = Table("Runs", ["run", "cost"], [["0", fmt(1.2345)]], numeric=[False, True])
    >>> t.rows
    [['0', '1.23']]
    """

    caption: str
    header: Sequence[str]
    rows: list[Sequence[str]]
    numeric: Sequence[bool] = field(default_factory=list)


@dataclass
class Figure:
    """A figure of a report document: a PNG file under the report directory, its caption.

    Not a matplotlib figure: :func:`save_figure` writes one as PNG, which this refers to.

    Example
    -------
    >>> from pathlib import Path
    >>> from bayesmpc import Figure
    >>> Figure(Path("report/closed_loop.png"), "The closed loop").caption
    'The closed loop'
    """

    path: Path
    caption: str


Block = tuple[str, Any]
"""One block of a report document, ``(kind, content)``.

``("h1" | "h2" | "h3" | "meta" | "p" | "note", text)``, ``("ul", list of texts)``,
``("table", Table)`` or ``("figure", Figure)``; the first ``h1`` is the page's title.

Example
-------
>>> from bayesmpc import Block, Table
>>> blocks: list[Block] = [
...     ("h1", "Results"),
...     ("ul", ["two runs", "no violation"]),
...     ("table", Table("Runs", ["run"], [["0"], ["1"]])),
... ]
>>> [kind for kind, _ in blocks]
['h1', 'ul', 'table']
"""


def fmt(value: Any, digits: int = 3) -> str:
    """A value as a table cell: numbers to ``digits`` significant digits, ``–`` if missing.

    Integers stay whole (a space between thousands from 10 000), floats of magnitude
    1e6 and above or below 1e-4 are in scientific notation, booleans are ``yes`` /
    ``no``, ``None`` and non-finite floats ``–``, lists and tuples are joined by commas.

    Example
    -------
    >>> from bayesmpc import fmt
    >>> fmt(3.14159), fmt(0.000012), fmt(12345), fmt(None), fmt([0.5, True])
    ('3.14', '1.20e-05', '12 345', '–', '0.500, yes')
    """
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}".replace(",", " ") if abs(value) >= 10_000 else str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        if value != 0 and (abs(value) >= 1e6 or abs(value) < 1e-4):
            return f"{value:.{digits - 1}e}"
        if abs(value) >= 10**digits:
            return f"{value:.0f}"
        return f"{value:#.{digits}g}".rstrip(".")
    if isinstance(value, list | tuple):
        return ", ".join(fmt(v, digits) for v in value)
    return str(value)


# -- rendering ------------------------------------------------------------------------------------
def _html_table(t: Table) -> str:
    num = list(t.numeric) + [False] * (len(t.header) - len(t.numeric))
    cls = [' class="num"' if n else "" for n in num]
    head = "".join(f"<th{c}>{html.escape(h)}</th>" for h, c in zip(t.header, cls, strict=True))
    body = "".join(
        "<tr>"
        + "".join(f"<td{c}>{html.escape(v)}</td>" for v, c in zip(r, cls, strict=True))
        + "</tr>"
        for r in t.rows
    )
    return (
        f'<p class="caption">{html.escape(t.caption)}</p>'
        f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    )


def render_html(blocks: Sequence[Block]) -> str:
    """Self-contained HTML of the document (figures embedded as base64 PNG).

    The page title is the text of the first ``h1`` block.
    """
    title = next((content for kind, content in blocks if kind == "h1"), "")
    parts = []
    for kind, content in blocks:
        if kind in ("h1", "h2", "h3"):
            parts.append(f"<{kind}>{html.escape(content)}</{kind}>")
        elif kind == "meta":
            parts.append(f'<p class="meta">{html.escape(content)}</p>')
        elif kind == "p":
            parts.append(f"<p>{html.escape(content)}</p>")
        elif kind == "note":
            parts.append(f'<p class="note">{html.escape(content)}</p>')
        elif kind == "ul":
            parts.append("<ul>" + "".join(f"<li>{html.escape(i)}</li>" for i in content) + "</ul>")
        elif kind == "table":
            parts.append(_html_table(content))
        elif kind == "figure":
            data = base64.b64encode(content.path.read_bytes()).decode("ascii")
            alt = html.escape(content.path.stem.replace("_", " "))
            parts.append(
                f'<figure><img alt="{alt}" src="data:image/png;base64,{data}">'
                f"<figcaption>{html.escape(content.caption)}</figcaption></figure>"
            )
    body = "\n".join(parts)
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{html.escape(title)}</title><style>{CSS}</style>"
        f"</head><body><main>\n{body}\n</main></body></html>\n"
    )


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def render_markdown(blocks: Sequence[Block], out_dir: str | os.PathLike) -> str:
    """Markdown of the document; figures link to their PNG files relative to ``out_dir``."""
    lines: list[str] = []
    for kind, content in blocks:
        if kind == "h1":
            lines += [f"# {content}", ""]
        elif kind == "h2":
            lines += [f"## {content}", ""]
        elif kind == "h3":
            lines += [f"### {content}", ""]
        elif kind in ("meta", "p"):
            lines += [content, ""]
        elif kind == "note":
            lines += [f"> **Note.** {content}", ""]
        elif kind == "ul":
            lines += [*(f"- {i}" for i in content), ""]
        elif kind == "table":
            t: Table = content
            num = list(t.numeric) + [False] * (len(t.header) - len(t.numeric))
            lines += [
                f"*{t.caption}*",
                "",
                "| " + " | ".join(_md_cell(h) for h in t.header) + " |",
                "|" + "|".join("---:" if n else "---" for n in num) + "|",
                *("| " + " | ".join(_md_cell(v) for v in r) + " |" for r in t.rows),
                "",
            ]
        elif kind == "figure":
            rel = os.path.relpath(content.path, out_dir)
            lines += [
                f"![{content.caption}]({Path(rel).as_posix()})",
                "",
                f"*{content.caption}*",
                "",
            ]
    return "\n".join(lines)


def write_document(
    out_dir: str | os.PathLike, blocks: Sequence[Block], stem: str = "report"
) -> tuple[Path, Path]:
    """Write ``out_dir/<stem>.html`` and ``out_dir/<stem>.md`` atomically; returns both paths.

    The HTML is self-contained (figures embedded as base64 PNG), the Markdown links
    the PNG files relative to ``out_dir``. ``out_dir`` must exist
    (``NotADirectoryError`` otherwise).

    Example
    -------
    >>> import tempfile
    >>> from bayesmpc import Table, write_document
    >>> blocks = [("h1", "Results"), ("table", Table("Runs", ["run"], [["0"]]))]
    >>> html, md = write_document(tempfile.mkdtemp(), blocks)
    >>> html.name, md.read_text().splitlines()[0]
    ('report.html', '# Results')
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise NotADirectoryError(f"report directory {out_dir} does not exist")
    html_path, md_path = out_dir / f"{stem}.html", out_dir / f"{stem}.md"
    atomic_write_text(md_path, render_markdown(blocks, out_dir))
    atomic_write_text(html_path, render_html(blocks))
    return html_path, md_path
