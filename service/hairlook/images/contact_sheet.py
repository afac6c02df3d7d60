"""Contact sheets: a labelled grid of previews in one PNG (wedges, batches)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hairlook.images.io import write_png

LINE_HEIGHT = 14


def _label_band(text: str, width: int, height: int) -> np.ndarray:
    """float[height, width, 3] dark band with white text, one line per '\n' (OpenImageIO render_text; blank if
    it is unavailable, e.g. without a font)."""
    band = np.full((height, width, 3), 0.08, np.float32)
    try:
        import OpenImageIO as oiio

        buf = oiio.ImageBuf(oiio.ImageSpec(width, height, 3, "float"))
        oiio.ImageBufAlgo.fill(buf, (0.08, 0.08, 0.08))
        ok = True
        for k, line in enumerate(text.split("\n")):
            ok = ok and oiio.ImageBufAlgo.render_text(buf, 3, (k + 1) * LINE_HEIGHT - 3, line, 12, "",
                                                      (1.0, 1.0, 1.0))
        if ok:
            band = np.asarray(buf.get_pixels(oiio.FLOAT), np.float32).reshape(height, width, 3)
    except Exception:  # noqa: BLE001 - labels are a nicety; the sheet is still written without them
        pass
    return band


def contact_sheet(cells: list[tuple[str, np.ndarray]], cols: int, out_path: str | Path, pad: int = 4,
                  title: str | None = None) -> Path:
    """Write a PNG grid of uint8[H, W, 3] images with a label above each (row-major, ``cols`` per row; a label
    may have several lines separated by '\n')."""
    h = max(img.shape[0] for _, img in cells)
    w = max(img.shape[1] for _, img in cells)
    w_cell = max(w, 96)
    rows = (len(cells) + cols - 1) // cols
    label_height = LINE_HEIGHT * max(label.count("\n") + 1 for label, _ in cells) + 2
    top = LINE_HEIGHT + 2 + pad if title else 0
    sheet_w = cols * (w_cell + pad) + pad
    sheet_h = top + rows * (h + label_height + pad) + pad
    sheet = np.full((sheet_h, sheet_w, 3), 20, np.uint8)
    if title:
        band = _label_band(title, sheet_w - 2 * pad, LINE_HEIGHT + 2)
        sheet[pad:pad + LINE_HEIGHT + 2, pad:sheet_w - pad] = np.round(np.clip(band, 0, 1) * 255).astype(np.uint8)
    for i, (label, img) in enumerate(cells):
        r, c = divmod(i, cols)
        y = top + pad + r * (h + label_height + pad)
        x = pad + c * (w_cell + pad)
        band = _label_band(label, w_cell, label_height)
        sheet[y:y + label_height, x:x + w_cell] = np.round(np.clip(band, 0, 1) * 255).astype(np.uint8)
        sheet[y + label_height:y + label_height + img.shape[0], x:x + img.shape[1]] = img
    write_png(out_path, sheet)
    return Path(out_path)
