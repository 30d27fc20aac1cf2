"""Signed bar charts as plain HTML (the J and step charts of the DEPS panel).

Why HTML and not Plotly: ``add_plotly`` pushes 4.8 MB of plotly.min.js into every browser
session and every later ``.viser`` recording, and uPlot cannot draw bars from Python
(shared/reference/viser-and-mujoco.md §1.4, §1.7). A div per bar is a few hundred bytes,
offline, and easy to assert on: every bar carries ``data-bar="<name>"``.
"""

from __future__ import annotations

import html
from collections.abc import Sequence

import numpy as np

_POS = "#2f9e44"
_NEG = "#e03131"
_REF = "#868e96"


def _bar(value: float, scale: float, color: str, height: int) -> str:
    # Zero in the middle: negative bars grow left, positive right.
    w = 0.0 if scale <= 0 else min(abs(value) / scale, 1.0) * 50.0
    left = 50.0 - w if value < 0 else 50.0
    return (f'<div style="position:absolute;left:{left:.2f}%;width:{w:.2f}%;top:0;'
            f'height:{height}px;background:{color}"></div>')


def signed_bars(names: Sequence[str], values: np.ndarray, *, title: str,
                reference: np.ndarray | None = None, reference_label: str = "",
                value_format: str = "{:+.3g}") -> str:
    """One row per name: a signed bar (green +, red −), optionally a grey reference bar.

    Both series share one scale (the largest magnitude), so a step and the straight line to
    the target can be compared bar by bar.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (len(names),):
        raise ValueError(f"{len(names)} names but values of shape {v.shape}")
    ref = None if reference is None else np.asarray(reference, dtype=np.float64)
    scale = float(np.max(np.abs(v))) if v.size else 0.0
    if ref is not None:
        scale = max(scale, float(np.max(np.abs(ref))) if ref.size else 0.0)
    rows = [f'<div style="font:12px sans-serif"><b>{html.escape(title)}</b>']
    if ref is not None and reference_label:
        rows.append(f'<div style="color:{_REF}">grey: {html.escape(reference_label)}</div>')
    for i, name in enumerate(names):
        bars = _bar(float(v[i]), scale, _POS if v[i] >= 0 else _NEG, 8 if ref is None else 6)
        if ref is not None:
            bars += _bar(float(ref[i]), scale, _REF, 4).replace("top:0", "top:7px")
        rows.append(
            f'<div data-bar="{html.escape(name)}" style="display:flex;align-items:center;'
            f'height:{12 if ref is None else 13}px">'
            f'<span style="width:42%;overflow:hidden;white-space:nowrap">{html.escape(name)}'
            f'</span><span style="position:relative;width:40%;height:11px;'
            f'border-left:1px solid #ccc;border-right:1px solid #ccc">'
            f'<span style="position:absolute;left:50%;top:0;height:11px;border-left:1px solid '
            f'#999"></span>{bars}</span>'
            f'<span style="width:18%;text-align:right">{value_format.format(v[i])}</span></div>')
    rows.append("</div>")
    return "".join(rows)


def count_bars(content: str) -> int:
    """How many bars a :func:`signed_bars` chart holds (for tests)."""
    return content.count('data-bar="')
