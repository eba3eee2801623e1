"""The HTML pages people look at (flight, replay and campaign reports): one skeleton.

Every page opens with a verdict block (`Verdict`: safe or not, and the lines that say by
how much and why), then tables of rounded numbers with units (nested mappings as nested
tables, never JSON), then figures. Empty sections are left out; wide tables scroll inside
their own box so nothing runs off the page.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

_CSS = (
    "body{font-family:sans-serif;max-width:1100px;margin:auto;padding:0 8px}"
    "table{border-collapse:collapse;margin-bottom:1em}"
    "th,td{border:1px solid #ccc;padding:3px 8px;text-align:left;vertical-align:top}"
    "td.n{text-align:right}.scroll{overflow-x:auto;max-width:100%}"
    "img{max-width:100%}"
    ".verdict{border:3px solid;padding:6px 14px;margin:1em 0;border-radius:6px}"
    ".safe{border-color:#2a2;background:#efe}.unsafe{border-color:#c22;background:#fee}"
    ".unknown{border-color:#888;background:#f4f4f4}.verdict h2{margin:0.2em 0}"
)


@dataclass
class Verdict:
    """The answer first: `safe` (None: cannot be told), a headline and the lines behind it."""

    safe: bool | None
    headline: str
    lines: list[str] = field(default_factory=list)

    def text(self) -> list[str]:
        """The same verdict for a terminal."""
        return [self.headline, *(f"  {line}" for line in self.lines)]

    def html(self) -> str:
        kind = {True: "safe", False: "unsafe", None: "unknown"}[self.safe]
        items = "".join(f"<li>{html.escape(line)}</li>" for line in self.lines)
        return (
            f"<div class='verdict {kind}' id='verdict' data-safe='{kind}'>"
            f"<h2>{html.escape(self.headline)}</h2><ul>{items}</ul></div>"
        )


# The campaigns' sentence on the draws they refused and drew again (`tools.campaign.impossible`)
REFUSED_DRAWS = (
    "Draws refused as impossible (an intruder too close to react to at the start, or first "
    "reported outside its certificate)"
)


def number(v: float, key: str = "") -> str:
    """A float rounded to what it means: 3 significant figures, integers as integers,
    shares as percentages, non-finite as a dash."""
    if not math.isfinite(v):
        return "–"
    if key.endswith(("_share", "_rate", "coverage")) and 0.0 <= v <= 1.0:
        return f"{100 * v:.1f} %"
    if v == int(v) and abs(v) < 1e15:
        return f"{int(v):,}".replace(",", " ")
    digits = max(0, 2 - math.floor(math.log10(abs(v)))) if v else 0
    return f"{v:,.{min(digits, 6)}f}".replace(",", " ")


def cell(v: Any, key: str = "") -> str:
    """One value as HTML: numbers rounded, mappings and lists as nested tables."""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int | float):
        return number(float(v), key)
    if v is None:
        return "–"
    if isinstance(v, Mapping):
        return kv_table(v) if v else "–"
    if isinstance(v, list | tuple):
        if v and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
            return ", ".join(number(float(x), key) for x in v)
        return "<br>".join(cell(x, key) for x in v) if v else "–"
    return html.escape(str(v))


def kv_table(data: Mapping[str, Any]) -> str:
    """A mapping as a two-column table (key, value); values through `cell`."""
    rows = "".join(
        f"<tr><th>{html.escape(str(k))}</th><td class='n'>{cell(v, str(k))}</td></tr>"
        for k, v in data.items()
    )
    return f"<div class='scroll'><table>{rows}</table></div>"


def table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """Rows as a table of `columns`; empty string (the section left out) for no rows."""
    if not rows:
        return ""
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join(
        "<tr>" + "".join(f"<td class='n'>{cell(r.get(c), c)}</td>" for c in columns) + "</tr>"
        for r in rows
    )
    return f"<div class='scroll'><table><tr>{head}</tr>{body}</table></div>"


def section(title: str, body: str) -> str:
    """A titled section, or nothing when its body is empty."""
    return f"<h2>{html.escape(title)}</h2>{body}" if body else ""


def figures(items: Sequence[tuple[str, Path]]) -> str:
    return "".join(
        f"<h2>{html.escape(name)}</h2><img alt='{html.escape(name)}' "
        f"src='data:image/png;base64,{base64.b64encode(p.read_bytes()).decode()}'>"
        for name, p in items
    )


def write_page(path: Path, title: str, verdict: Verdict, body: str) -> Path:
    path.write_text(
        "<!doctype html><html><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
        f"<h1>{html.escape(title)}</h1>{verdict.html()}{body}</body></html>\n"
    )
    return path
