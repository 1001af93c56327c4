"""How wide the two docked panels are and how tall the map is, from the browser window's size (no fixed sizes:
the map and the frame share any window).

At connect viser reports the canvas size before any panel is docked: the window's size. The frame gets what the
panels leave: 1280x720 -> panels 260 + 280 px, frame 740 px wide (it was 528 px with fixed 360 + 370 px panels);
1600x900 -> 320 + 330, frame 950 px; 1920x1080 -> 380 + 380, frame 1160 px. Analysts can still drag, minimise
or float either panel.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Layout:
    side_px: int  # the map / review panel, docked left
    controls_px: int  # the control panel, docked right
    map_px: int  # height of the map in the side panel
    narrow: bool  # small window: compact controls (viser's control_width "medium")
    window_w: int = 1600
    window_h: int = 900


def layout_for(window_w: int | float | None, window_h: int | float | None) -> Layout:
    w = float(window_w or 1600)
    h = float(window_h or 900)
    side = int(round(min(max(0.2 * w, 260), 400)))
    controls = int(round(min(max(0.205 * w, 280), 400)))
    map_px = int(round(min(max(0.36 * h, 220), 420)))
    return Layout(side, controls, map_px, w < 1500, int(w), int(h))
