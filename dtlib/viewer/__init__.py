"""Interactive 3-D scene inspection in viser (docs/ARCHITECTURE.md §2, notebook 09).

`start_viewer(episode, port=...) -> ViewerHandle` serves one episode: the MuJoCo scene (robot,
table, task objects), the TPV and wrist camera frusta with their frames and the projected sensor
boxes (App. C.2), both tactile images at the fingertips, the sensor frames (App. C.1), the action
chunk as an end-effector path, and Think–Dream–Act's draft and final chunks (§3.2) side by side,
with a timeline. `screenshot(url, path)` photographs it through headless Chromium.
`python -m dtlib view [--episode FILE | --task T --seed S | --synthetic] [--port P] [--host H]`.

Modules: `mjscene` (generic MjModel → viser geoms), `chunks` (Δ-pose chunks → paths), `app`
(server, layers, GUI), `browser` (screenshots), `standin` (a physics-free synthetic episode, and a model
for episodes the simulator has none of), `cli`.
"""

from dtlib.viewer.app import (
    ViewerHandle,
    camera_url,
    demo_episode,
    draw_boxes,
    free_port,
    load_episode,
    serve_forever,
    start_viewer,
)
from dtlib.viewer.browser import coloured_fraction, drawn_fraction, find_chromium, screenshot, screenshots
from dtlib.viewer.chunks import TDAChunks, integrate_chunk, synthetic_tda
from dtlib.viewer.cli import add_cli

__all__ = ["TDAChunks", "ViewerHandle", "add_cli", "camera_url", "coloured_fraction", "demo_episode", "draw_boxes",
           "drawn_fraction", "find_chromium", "free_port", "integrate_chunk", "load_episode", "screenshot",
           "screenshots", "serve_forever", "start_viewer", "synthetic_tda"]
