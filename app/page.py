"""What the app changes in viser's page: the layout of its two docked panels, and viser's WebGL notice.

viser draws a 3D canvas between the docked panels and warns, on every machine that renders WebGL
in software, that "Performance may be degraded". Nothing in this app draws in 3D (the clips are
videos), but the canvas cannot go: viser counts a tab as connected only once the canvas has sent
its first camera message. So the canvas stays where viser puts it and keeps drawing, and the
labelling panel is widened over it (the docked panels lie above the canvas), up to the side panel;
the notice is closed as soon as it shows. Neither depends on the run: the script is static.
"""

from __future__ import annotations

import json

import viser

SIDE_MIN, SIDE_GAP, SIDE_MAX = 216, 860, 420
"""The side panel's width in pixels: the window's width less `SIDE_GAP` (the labelling panel's
share, 400 px a segment of the pair and its margins), kept within `SIDE_MIN` and `SIDE_MAX`."""

_SIDE = f"clamp({SIDE_MIN}px, calc(100% - {SIDE_GAP}px), {SIDE_MAX}px)"

LAYOUT_CSS = f"""
[data-dock-region="right"] {{ width: {_SIDE} !important; }}
[data-dock-region="left"] {{ width: calc(100% - {_SIDE}) !important; }}
[data-dock-region] > div:nth-child(2) > div {{ width: 100% !important; }}
[data-dock-region] > div:nth-child(3) {{ display: none; }}
"""
"""The labelling panel (docked left) takes the width the side panel (docked right) leaves, over the
canvas, and each panel fills its region; `!important` because viser sets these widths inline, from
the server's `set_width`. The regions' resize handles go: the widths follow the window instead."""

SOFTWARE_GL_NOTICE = "Software WebGL rendering detected"
"""The title of viser's notice about software WebGL, which this app has no use for."""

PAGE_JS = f"""
(() => {{
  if (document.getElementById("rune-layout")) return;
  const style = document.createElement("style");
  style.id = "rune-layout";
  style.textContent = {json.dumps(LAYOUT_CSS)};
  document.head.appendChild(style);
  const close = () => {{
    for (const notice of document.querySelectorAll(".mantine-Notification-root")) {{
      if (!notice.textContent.includes({json.dumps(SOFTWARE_GL_NOTICE)})) continue;
      notice.style.display = "none";
      notice.querySelector(".mantine-Notification-closeButton")?.click();
    }}
  }};
  close();
  new MutationObserver(close).observe(document.body, {{ childList: true, subtree: true }});
}})();
"""
"""Adds `LAYOUT_CSS` to the page once, and closes the software-WebGL notice whenever it shows."""


def run_page_script(client: viser.ClientHandle, source: str) -> None:
    """Run the static script `source` in the tab (viser has no public call for page scripts; its
    Plotly setup uses this message)."""
    from viser import _messages

    client.gui._websock_interface.queue_message(_messages.RunJavascriptMessage(source=source))


def fit_page(client: viser.ClientHandle) -> None:
    """Give the tab's width to the pair and the side panel, and close viser's WebGL notice."""
    run_page_script(client, PAGE_JS)
