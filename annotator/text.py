"""Text that reaches the browser: escaping, and the common Norwegian sign numbers for the sign-code dropdown.

viser renders markdown with raw HTML enabled (and `add_html` is raw HTML), so every text that comes from a person or
a file (notes, sign codes, analyst names, NVDB texts, file names) goes through `md()` before it is put into markdown:
HTML special characters become entities and markdown syntax characters are backslash-escaped, so `<script>` shows
as the text `<script>`. Scene labels and dropdown options are drawn as plain text by viser and need only
`plain()` (control characters removed, length capped).
"""

from __future__ import annotations

import html
import re

from geoloc.vocab import NO_CODE

# Skiltnummer (Skiltforskriften / NVDB "Skiltnummer") of signs often met on a drive; free text is allowed too.
SIGN_CODES: list[tuple[str, str]] = [
    ("100.1", "Farlig høyresving"), ("100.2", "Farlig venstresving"), ("102.1", "Farlige svinger (høyre)"),
    ("102.2", "Farlige svinger (venstre)"), ("104.1", "Bratt bakke, stigning"), ("104.2", "Bratt bakke, fall"),
    ("106.1", "Smalere veg"), ("108", "Ujevn veg"), ("109", "Fartshump"), ("110", "Vegarbeid"),
    ("142", "Barn"),
    ("202", "Vikeplikt"), ("204", "Stopp"), ("206", "Forkjørsveg"), ("208", "Slutt på forkjørsveg"),
    ("210", "Forkjørskryss"), ("212", "Vikeplikt overfor møtende"), ("214", "Møtende har vikeplikt"),
    ("302", "Innkjøring forbudt"), ("306.0", "Forbudt for alle kjøretøy"), ("362", "Fartsgrense"),
    ("366", "Fartsgrensesone"), ("368", "Slutt på fartsgrensesone"), ("370", "Stans forbudt"),
    ("372", "Parkering forbudt"), ("516", "Gangfelt"), ("600", "Serviceskilt"),
    ("701.1", "Tabellorienteringstavle"), ("802", "Avstand (underskilt)"),
]
OTHER_CODE = "(other: type below)"
# what the Kind dropdown shows for each stored kind (geoloc.vocab.KINDS), the words of the user guide
KIND_LABELS = {"sign": "sign", "marker": "control marker"}


def kind_label(kind: str) -> str:
    return KIND_LABELS.get(kind, kind)


def kind_from_label(label: str) -> str:
    return next((k for k, v in KIND_LABELS.items() if v == label), label)


def code_options() -> list[str]:
    return [NO_CODE] + [f"{c} {name}" for c, name in SIGN_CODES] + [OTHER_CODE]


def option_for_code(code: str) -> str:
    """The dropdown option showing `code` (OTHER_CODE for a free-text code)."""
    if not code:
        return NO_CODE
    for c, name in SIGN_CODES:
        if c == code:
            return f"{c} {name}"
    return OTHER_CODE


def code_from_option(option: str) -> str | None:
    """The code of a dropdown option; None for OTHER_CODE (keep the free text)."""
    if option == NO_CODE:
        return ""
    if option == OTHER_CODE:
        return None
    return option.split(" ", 1)[0]


_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")
_MD_SPECIAL = re.compile(r"([\\`*_{}\[\]()#+\-.!|~>])")


def plain(text, limit: int = 200) -> str:
    """Text for places viser draws as plain text (labels, dropdown options, notifications)."""
    s = _CONTROL.sub(" ", str(text if text is not None else ""))
    return s if len(s) <= limit else s[: limit - 1] + "…"


def md(text, limit: int = 500) -> str:
    """Text safe inside viser markdown (raw HTML is rendered there): HTML-escaped, markdown-escaped, one line."""
    s = plain(text, limit).replace("\n", " ").replace("\r", " ")
    s = html.escape(s, quote=False)
    return _MD_SPECIAL.sub(r"\\\1", s)


def fmt_m(x, digits: int = 2) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "–"
    return "–" if x != x else f"{x:.{digits}f}"
