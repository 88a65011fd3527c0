"""The generic document model: HTML and Markdown renderers, atomic writing."""

from __future__ import annotations

import base64

import pytest

from bayesmpc.report.document import Figure, Table, fmt, render_html, write_document

PNG = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mNk+M9QDwADhgGAWjR9awAAAABJRU5ErkJggg=="
)


def _blocks(tmp_path):
    (tmp_path / "figures").mkdir()
    png = tmp_path / "figures" / "one.png"
    png.write_bytes(PNG)
    return [
        ("h1", "Plant <A> report"),
        ("p", "a | b"),
        ("ul", ["first", "second"]),
        ("table", Table("Costs", ["run", "cost"], [["0", fmt(12.5)]], [False, True])),
        ("figure", Figure(png, "One pixel.")),
    ]


def test_html_title_is_the_first_heading_and_text_is_escaped(tmp_path):
    page = render_html(_blocks(tmp_path))
    assert "<title>Plant &lt;A&gt; report</title>" in page
    assert "<h1>Plant &lt;A&gt; report</h1>" in page
    assert '<td class="num">12.5</td>' in page
    assert base64.b64encode(PNG).decode("ascii") in page


def test_write_document_writes_html_and_markdown(tmp_path):
    html_path, md_path = write_document(tmp_path, _blocks(tmp_path), stem="summary")
    assert (html_path.name, md_path.name) == ("summary.html", "summary.md")
    md = md_path.read_text()
    assert md.startswith("# Plant <A> report\n")
    assert "|---|---:|" in md
    assert "![One pixel.](figures/one.png)" in md
    assert "a | b" in md and "- second" in md


def test_write_document_refuses_a_missing_directory(tmp_path):
    with pytest.raises(NotADirectoryError, match="does not exist"):
        write_document(tmp_path / "missing", [("h1", "x")])


@pytest.mark.parametrize(
    ("value", "text"),
    [(None, "–"), (True, "yes"), (12345, "12 345"), (float("nan"), "–"), (2e-5, "2.00e-05")],
)
def test_fmt(value, text):
    assert fmt(value) == text
