"""What the app changes in viser's page: the layout of its two docked panels, viser's WebGL notice,
and what a screen reader or a low-vision reader meets in viser's own widgets.

viser draws a 3D canvas between the docked panels and warns, on every machine that renders WebGL
in software, that "Performance may be degraded". Nothing in this app draws in 3D (the clips are
videos), but the canvas cannot go: viser counts a tab as connected only once the canvas has sent
its first camera message. So the canvas stays where viser puts it and keeps drawing, and the
labelling panel is widened over it (the docked panels lie above the canvas), up to the side panel;
the notice is closed as soon as it shows. viser also leaves its icon buttons and progress bars
unnamed and draws small text in shades below WCAG AA's contrast: the script names them and darkens
those shades (axe-core checks the page in tests/test_browser.py and tests/test_page_states.py).
When the server is gone, viser only greys the page: the script says so over it. The keyboard
reaches every control: the script puts the scrolling panels and the folders' titles in the Tab
order, and the stylesheet draws the focus plainly. None of it depends on the run: the script is
static.
"""

from __future__ import annotations

import json

import viser

SIDE_MIN, SIDE_GAP, SIDE_MAX = 210, 860, 420
"""The side panel's width in pixels: the window's width less `SIDE_GAP` (the labelling panel's
share, 400 px a segment of the pair and its margins), kept within `SIDE_MIN` and `SIDE_MAX`. At
`SIDE_MIN` a 1024 px window (a common laptop's) still gives each segment of a pair 400 px, the
separator between them and the panel's margins aside."""

NARROW, SIDE_BELOW = 800, 280
"""In a window at most `NARROW` px wide (a tablet) the side panel goes under the labelling panel,
across the whole width, `SIDE_BELOW` px tall (or half the window, if that is taller): side by
side, the pair would be too small to judge. Each panel scrolls on its own."""

PAIR_MIN, PAIR_RESERVE = 820, 380
"""The pair is as wide as the labelling panel, but no taller than the window less `PAIR_RESERVE` px
(the title and status above it, the choices, playback and undo below): the choices stay in view
without scrolling in a tall window too (at 1920x1080, 1,400 px instead of 1,500). It never
shrinks under `PAIR_MIN` px for that: 400 px a segment and their separator come first."""

_TOP = f"max(50%, calc(100% - {SIDE_BELOW}px))"

_PAIR = f"min(100%, max({PAIR_MIN}px, calc((100vh - {PAIR_RESERVE}px) * 2)))"

_SIDE = f"clamp({SIDE_MIN}px, calc(100% - {SIDE_GAP}px), {SIDE_MAX}px)"

LAYOUT_CSS = f"""
[data-dock-region="right"] {{ width: {_SIDE} !important; }}
[data-dock-region="left"] {{ width: calc(100% - {_SIDE}) !important; }}
[data-dock-region] > div:nth-child(2) > div {{ width: 100% !important; }}
[data-dock-region] > div:nth-child(3) {{ display: none; }}
.rune-pair, .rune-notice {{ width: {_PAIR}; margin: 0 auto; }}
@media (max-width: {NARROW}px) {{
  [data-dock-region="left"] {{ width: 100% !important; bottom: auto !important; height: {_TOP}; }}
  [data-dock-region="right"] {{ width: 100% !important; top: {_TOP} !important; }}
}}
"""
"""The labelling panel (docked left) takes the width the side panel (docked right) leaves, over the
canvas, and each panel fills its region; `!important` because viser sets these widths inline, from
the server's `set_width`. The regions' resize handles go: the widths follow the window instead.
The pair (or the notice in its place) keeps the choices in view (`PAIR_RESERVE`). A narrow window
stacks the two panels (`NARROW`)."""

READABLE_CSS = """
html:root[data-mantine-color-scheme] {
  --mantine-color-dimmed: var(--mantine-color-gray-7) !important;
  --mantine-color-blue-filled: var(--mantine-color-blue-8) !important;
  --mantine-color-blue-filled-hover: var(--mantine-color-blue-9) !important;
  --mantine-color-blue-outline: var(--mantine-color-blue-8) !important;
  --mantine-color-gray-filled: var(--mantine-color-gray-7) !important;
  --mantine-color-gray-filled-hover: var(--mantine-color-gray-8) !important;
  --mantine-color-green-filled: var(--mantine-color-green-9) !important;
  --mantine-color-green-filled-hover: var(--mantine-color-green-9) !important;
}
"""
"""Mantine's shades for the colours the app's widgets use, one or two darker: at least 4.5:1 against
white for small text (WCAG AA), where Mantine's defaults give 3.3 to 4.2."""

FOCUS_CSS = """
:focus-visible { outline: 3px solid #212529 !important; outline-offset: 2px !important; }
.mantine-ScrollArea-viewport:focus-visible { outline-offset: -3px !important; }
"""
"""The keyboard's focus as a 3 px near-black ring around the control, on every control: Mantine's
own ring is the buttons' blue on blue buttons, which the eye barely finds. A scrolling panel's ring
is drawn inside it, where its edges would clip one outside."""

ICON_NAMES = {
    "list-search": "Commands",
    "adjustments": "Configuration and diagnostics",
    "arrow-back": "Back to the labelling panel",
}
"""Names for viser's icon-only buttons, by their Tabler icon: viser puts the name in a tooltip only."""

PROGRESS_NAME = "Labels given, of the run's budget"
"""The name of the page's one progress bar (the Progress tab's label budget), which viser leaves unnamed."""

FOLDER_TOGGLE = (
    ".mantine-Paper-root > svg.tabler-icon-chevron-down, .mantine-Paper-root > svg.tabler-icon-chevron-up"
)
"""The chevron in the title of each of viser's folders ("Download the labels", "New run"): the title
opens the folder on a click, but neither the Tab key nor a screen reader finds it as a control."""

SOFTWARE_GL_NOTICE = "Software WebGL rendering detected"
"""The title of viser's notice about software WebGL, which this app has no use for."""

CONNECTED_ICON = "tabler-icon-cloud-check"
"""The icon viser shows in its title bar while the page is connected; it shows loading dots instead
while it tries to reconnect."""

SERVER_GONE = (
    "The labelling server is not answering, so nothing you choose now can be saved. Every label"
    " given so far is saved. Once the server runs again, open the labelling address it gives."
)
"""What the page says, over everything, while its server is gone (viser only greys the page and
tries to reconnect; a new launch has new tokens, so the old address is refused)."""

GONE_CSS = (
    "position:fixed;top:64px;left:50%;transform:translateX(-50%);z-index:10000;max-width:640px;"
    "padding:12px 18px;border-radius:6px;background:#c92a2a;color:#fff;font-size:1.05em;"
    "box-shadow:0 2px 8px rgba(0,0,0,.3)"
)

PAGE_JS = f"""
(() => {{
  if (document.getElementById("rune-layout")) return;
  const style = document.createElement("style");
  style.id = "rune-layout";
  style.textContent = {json.dumps(LAYOUT_CSS + READABLE_CSS + FOCUS_CSS)};
  document.head.appendChild(style);
  const icons = {json.dumps(ICON_NAMES)};
  const fix = () => {{
    for (const notice of document.querySelectorAll(".mantine-Notification-root")) {{
      if (!notice.textContent.includes({json.dumps(SOFTWARE_GL_NOTICE)})) continue;
      notice.style.display = "none";
      notice.querySelector(".mantine-Notification-closeButton")?.click();
    }}
    for (const button of document.querySelectorAll("button:not([aria-label])")) {{
      if (button.textContent.trim()) continue;
      const classes = [...(button.querySelector("svg")?.classList ?? [])];
      const icon = classes.find((c) => c.startsWith("tabler-icon-"));
      const name = icon && icons[icon.slice("tabler-icon-".length)];
      if (name) button.setAttribute("aria-label", name);
    }}
    for (const bar of document.querySelectorAll("[role=progressbar]:not([aria-label])")) {{
      bar.setAttribute("aria-label", {json.dumps(PROGRESS_NAME)});
    }}
    // The server gone: say so, where viser only greys the page; gone again once it is back.
    const online = document.querySelector({json.dumps("." + CONNECTED_ICON)}) !== null;
    const gone = document.getElementById("rune-gone");
    if (!online && !gone) {{
      const banner = document.createElement("div");
      banner.id = "rune-gone";
      banner.setAttribute("role", "alert");
      banner.style.cssText = {json.dumps(GONE_CSS)};
      banner.textContent = {json.dumps(SERVER_GONE)};
      document.body.appendChild(banner);
    }} else if (online && gone) {{
      gone.remove();
    }}
    // A scrolling panel takes the focus, so that the keyboard can scroll it.
    for (const area of document.querySelectorAll(".mantine-ScrollArea-viewport:not([tabindex])")) {{
      area.tabIndex = 0;
    }}
    // A folder's title opens and closes it on a click only: make it a button the keyboard finds.
    for (const icon of document.querySelectorAll({json.dumps(FOLDER_TOGGLE)})) {{
      const title = icon.parentElement;
      if (!title.hasAttribute("tabindex")) {{
        title.tabIndex = 0;
        title.setAttribute("role", "button");
        title.addEventListener("keydown", (event) => {{
          if (event.key !== "Enter" && event.key !== " ") return;
          event.preventDefault();
          title.click();
        }});
      }}
      title.setAttribute("aria-expanded", String(icon.classList.contains("tabler-icon-chevron-up")));
    }}
  }};
  fix();
  new MutationObserver(fix).observe(document.body, {{ childList: true, subtree: true }});
  // A focused button disabled for a while (a choice, while the next pair renders) loses the focus
  // to the page, and a keyboard user would have to Tab back from the top: it gets it back once it
  // is enabled again, unless the focus went elsewhere meanwhile.
  let focused = null, dropped = null;
  document.addEventListener("focusin", (event) => {{ focused = event.target; dropped = null; }});
  new MutationObserver((changes) => {{
    for (const {{ target }} of changes) {{
      if (target.disabled && target === focused) {{
        dropped = target;
      }} else if (!target.disabled && target === dropped) {{
        dropped = null;
        if (document.activeElement === document.body || document.activeElement === target) target.focus();
      }}
    }}
  }}).observe(document.body, {{ attributes: true, attributeFilter: ["disabled"], subtree: true }});
}})();
"""
"""Adds `LAYOUT_CSS`, `READABLE_CSS` and `FOCUS_CSS` to the page once; as the page changes, closes the
software-WebGL notice, names what viser leaves unnamed (`ICON_NAMES`, `PROGRESS_NAME`), says
`SERVER_GONE` while viser has lost the server (its `CONNECTED_ICON` gone), and puts the scrolling
panels and the folders' titles (`FOLDER_TOGGLE`) in the Tab order, a title opened by Enter or Space
and saying whether it is open; a focused button that is disabled for a while gets its focus back."""


def run_page_script(client: viser.ClientHandle, source: str) -> None:
    """Run the static script `source` in the tab (viser has no public call for page scripts; its
    Plotly setup uses this message)."""
    from viser import _messages

    client.gui._websock_interface.queue_message(_messages.RunJavascriptMessage(source=source))


def fit_page(client: viser.ClientHandle) -> None:
    """Give the tab's width to the pair and the side panel, close viser's WebGL notice, and make
    viser's widgets readable and named for a screen reader."""
    run_page_script(client, PAGE_JS)
