"""A plain PDF writer on matplotlib's PdfPages: text pages (headings, wrapped paragraphs,
monospaced tables) followed by one page per figure. No dependency beyond matplotlib."""

from __future__ import annotations

import io
import textwrap
from pathlib import Path
from typing import Any

from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure
from matplotlib.image import imread

A4 = (8.27, 11.69)
MARGIN_IN = 0.75
STYLES: dict[str, dict[str, Any]] = {
    # kind: font size (pt), weight, family, wrap width (characters), space before (lines)
    "title": dict(size=16, weight="bold", family="sans-serif", width=60, before=0.0),
    "h1": dict(size=12.5, weight="bold", family="sans-serif", width=80, before=0.9),
    "h2": dict(size=10.5, weight="bold", family="sans-serif", width=90, before=0.6),
    "p": dict(size=9, weight="normal", family="sans-serif", width=96, before=0.35),
    "mono": dict(size=7, weight="normal", family="monospace", width=115, before=0.3),
}
"""Text kinds a block can have."""


def _lines(kind: str, text: str) -> list[str]:
    style = STYLES[kind]
    if kind == "mono":
        return [line[: style["width"]] for line in text.splitlines()] or [""]
    return textwrap.wrap(text, width=style["width"]) or [""]


def _text_pages(pdf: PdfPages, blocks: list[tuple[str, str]]) -> None:
    usable_in = A4[1] - 2 * MARGIN_IN
    fig, y = None, 0.0

    def new_page() -> None:
        nonlocal fig, y
        if fig is not None:
            pdf.savefig(fig)
        fig, y = Figure(figsize=A4), 0.0

    new_page()
    for kind, text in blocks:
        style = STYLES[kind]
        line_in = style["size"] * 1.35 / 72
        y += style["before"] * line_in if y > 0 else 0.0
        lines = _lines(kind, text)
        if kind in ("h1", "h2") and y + 3 * line_in > usable_in:
            new_page()
        while lines:
            room = int((usable_in - y) // line_in)
            if room <= 0:
                new_page()
                continue
            chunk, lines = lines[:room], lines[room:]
            # one text object per block and page: drawing text is what costs in a PDF
            assert fig is not None  # new_page() made it
            fig.text(
                MARGIN_IN / A4[0],
                1 - (MARGIN_IN + y) / A4[1],
                "\n".join(chunk),
                fontsize=style["size"],
                fontweight=style["weight"],
                family=style["family"],
                va="top",
                ha="left",
                linespacing=1.35,
            )
            y += len(chunk) * line_in
    pdf.savefig(fig)


def write_pdf(
    path: str | Path, blocks: list[tuple[str, str]], images: list[tuple[str, bytes]], *, title: str = ""
) -> Path:
    """Write text `blocks` (kind, text), then one page per image (caption, PNG bytes), to `path`.

    Kinds: 'title', 'h1', 'h2', 'p' (wrapped), 'mono' (monospaced, one line per line). The
    figures come as the PNGs already rendered for the HTML report, so nothing is drawn twice.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with PdfPages(path, metadata={"Title": title or path.stem, "Creator": "tahsc analysis"}) as pdf:
        _text_pages(pdf, blocks)
        # two figures per page, each in a box of the text width x 40% of the page height
        box_w, box_h = A4[0] - 2 * MARGIN_IN, A4[1] * 0.40
        for first in range(0, len(images), 2):
            page = Figure(figsize=A4)
            top = 1 - MARGIN_IN / A4[1]
            for caption, png in images[first : first + 2]:
                image = imread(io.BytesIO(png), format="png")
                height_px, width_px = image.shape[:2]
                scale = min(box_w / width_px, box_h / height_px)
                w, h = width_px * scale / A4[0], height_px * scale / A4[1]
                ax = page.add_axes((MARGIN_IN / A4[0], top - h, w, h))
                ax.imshow(image, interpolation="antialiased")
                ax.axis("off")
                wrapped = textwrap.wrap(caption, width=110)
                page.text(
                    MARGIN_IN / A4[0],
                    top - h - 0.01,
                    "\n".join(wrapped),
                    fontsize=8.5,
                    va="top",
                    ha="left",
                    linespacing=1.3,
                )
                top -= h + 0.02 + 0.0165 * len(wrapped) + 0.03
            pdf.savefig(page)
    return path
