"""A PDF's pages as text and as images (pypdfium2: PDFium, the renderer of a PDF viewer)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def pages(path: str | Path, scale: float = 1.0) -> list[tuple[str, np.ndarray]]:
    """[(text, RGB image (h, w, 3) uint8)] for each page of the PDF; the text with its white space
    made single spaces (a PDF has no spaces of its own, only glyph positions)."""
    import pypdfium2 as pdfium

    pdf = pdfium.PdfDocument(str(path))
    try:
        out = []
        for i in range(len(pdf)):
            page = pdf[i]
            text = " ".join(page.get_textpage().get_text_range().split())
            img = np.asarray(page.render(scale=scale).to_pil().convert("RGB"))
            out.append((text, img))
        return out
    finally:
        pdf.close()


def near_colour(img: np.ndarray, hex_colour: str, tol: int = 40) -> np.ndarray:
    rgb = np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)])
    return np.all(np.abs(img.astype(int) - rgb) <= tol, axis=-1)


def region(img: np.ndarray, x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """Part of a page by fractions of its width and height (y from the top)."""
    h, w = img.shape[:2]
    return img[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)]
