"""Screenshots of a running viewer through headless Chromium (the test and notebook 09 use it).

viser's client is WebGL; on a machine without a GPU Chromium renders it in software
(SwiftShader through ANGLE: ``--use-angle=swiftshader --enable-unsafe-swiftshader``). Playwright
drives the system Chromium (`find_chromium`: ``$DTLIB_CHROMIUM``, ``/usr/bin/chromium``, or
``chromium`` / ``chromium-browser`` on PATH); nothing is downloaded. The screenshot is taken once
the canvas exists, the GUI shows `wait_text`, and the scene had `wait_s` seconds to draw.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CHROMIUM_ARGS = (
    "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-gpu-sandbox", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run",
)
# viser's "software WebGL rendering detected" toast would cover part of the scene in every shot
HIDE_NOTIFICATIONS_CSS = ".mantine-Notifications-root { display: none !important; }"


def find_chromium() -> str | None:
    """Path of a Chromium executable, or None when this machine has none."""
    env = os.environ.get("DTLIB_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    if Path("/usr/bin/chromium").is_file():
        return "/usr/bin/chromium"
    return shutil.which("chromium") or shutil.which("chromium-browser")


@dataclass(frozen=True)
class Screenshot:
    """What `screenshot` saw."""

    path: Path  # PNG written
    image: np.ndarray  # (H, W, 3) uint8 RGB of the whole page
    canvas_box: tuple[int, int, int, int]  # (x, y, width, height) of the WebGL canvas in the page, px
    page_text: str  # visible text of the page (the GUI panel)
    seconds: float  # wall time from browser launch (first shot) or the previous shot to this one


def screenshot(url: str, path: str | os.PathLike, wait_s: float = 2.0, size: tuple[int, int] = (1100, 700),
               wait_text: str | None = None, timeout_s: float = 45.0, hide_gui: bool = False,
               min_drawn: float = 0.0) -> Screenshot:
    """Open `url` in headless Chromium and save a PNG of the page to `path`.

    Waits (each step at most `timeout_s`) for the canvas, for `wait_text` in the page when given,
    then `wait_s` more for the scene to draw. With `min_drawn` > 0 it then re-shoots every 0.5 s, up to
    `timeout_s`, until that fraction of the canvas's left part (the GUI panel sits on the right) differs from
    the white background (`drawn_fraction`): on a loaded machine WebGL's first frames can lag the page by
    seconds. `hide_gui` hides viser's control panel (for figures).
    Raises RuntimeError when no Chromium exists, TimeoutError when the page does not come up.
    """
    return screenshots([(url, path, hide_gui)], wait_s, size, wait_text, timeout_s, min_drawn)[0]


def screenshots(shots: list[tuple[str, str | os.PathLike, bool]], wait_s: float = 2.0,
                size: tuple[int, int] = (1100, 700), wait_text: str | None = None,
                timeout_s: float = 45.0, min_drawn: float = 0.0) -> list[Screenshot]:
    """Several `(url, path, hide_gui)` shots from one browser launch (see `screenshot`).

    Inside a running asyncio loop (a Jupyter kernel) the browser is driven from a worker thread,
    since Playwright's sync API refuses to run on a thread that has a loop.
    """
    import asyncio
    from concurrent.futures import ThreadPoolExecutor

    args = (list(shots), wait_s, size, wait_text, timeout_s, min_drawn)
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return _screenshots(*args)
    with ThreadPoolExecutor(max_workers=1) as pool:
        return pool.submit(_screenshots, *args).result(timeout=len(shots) * (4 * timeout_s + wait_s))


def _screenshots(shots: list, wait_s: float, size: tuple[int, int], wait_text: str | None,
                 timeout_s: float, min_drawn: float) -> list[Screenshot]:
    from playwright.sync_api import sync_playwright

    exe = find_chromium()
    if exe is None:
        raise RuntimeError("no Chromium found (install Debian's `chromium` or set DTLIB_CHROMIUM)")
    ms = int(1000 * timeout_s)
    out = []
    with sync_playwright() as p:
        t0 = time.monotonic()
        browser = p.chromium.launch(executable_path=exe, args=list(CHROMIUM_ARGS), headless=True, timeout=ms)
        try:
            for url, path, hide_gui in shots:
                out.append(_shoot(browser, url, Path(path), wait_s, size, wait_text, ms, hide_gui, t0, min_drawn))
                t0 = time.monotonic()
        finally:
            browser.close()
    return out


def _shoot(browser, url: str, path: Path, wait_s: float, size: tuple[int, int], wait_text: str | None,
           ms: int, hide_gui: bool, t0: float, min_drawn: float) -> Screenshot:
    import io

    from PIL import Image
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    path.parent.mkdir(parents=True, exist_ok=True)
    page = browser.new_page(viewport={"width": int(size[0]), "height": int(size[1])})
    try:
        page.set_default_timeout(ms)
        try:
            page.goto(url, wait_until="load")
            page.add_style_tag(content=HIDE_NOTIFICATIONS_CSS)
            canvas = page.wait_for_selector("canvas", state="visible")
            if wait_text is not None:
                page.get_by_text(wait_text, exact=False).first.wait_for(state="visible")
        except PlaywrightTimeout as err:
            raise TimeoutError(f"viewer at {url} did not come up within {ms / 1000} s: {err}") from err
        text = page.inner_text("body")
        if hide_gui:
            page.add_style_tag(content=".mantine-Paper-root, .mantine-Notifications-root "
                                       "{ visibility: hidden !important; }")
        page.wait_for_timeout(int(1000 * wait_s))
        bb = canvas.bounding_box() or {"x": 0, "y": 0, "width": size[0], "height": size[1]}
        box = tuple(int(round(bb[k])) for k in ("x", "y", "width", "height"))
        deadline = time.monotonic() + ms / 1000
        while True:
            png = page.screenshot(timeout=ms)
            image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
            if min_drawn <= 0 or drawn_fraction(image, box) >= min_drawn or time.monotonic() > deadline:
                break
            page.wait_for_timeout(500)
        path.write_bytes(png)
    finally:
        page.close()
    return Screenshot(path, image, box, text, time.monotonic() - t0)


def drawn_fraction(image: np.ndarray, box: tuple[int, int, int, int], left: float = 0.55) -> float:
    """Fraction of the canvas `box` = (x, y, w, h)'s left `left` share whose pixels differ from white by over 30
    in some channel: how much of the 3D view has drawn (viser's GUI panel covers the right of the canvas)."""
    x, y, w, h = box
    part = np.asarray(image, dtype=np.int16)[y : y + h, x : x + int(left * w), :3]
    return float((np.abs(part - 255).max(-1) > 30).mean()) if part.size else 0.0


def coloured_fraction(image: np.ndarray, min_chroma: int = 40) -> float:
    """Fraction of pixels with chroma ``max(rgb) − min(rgb) ≥ min_chroma`` (the grey/white UI has ~0)."""
    img = np.asarray(image, dtype=np.int16)
    if img.ndim != 3 or img.shape[2] < 3 or img.size == 0:
        raise ValueError(f"image must be an (H, W, 3) array, got shape {img.shape}")
    chroma = img[..., :3].max(-1) - img[..., :3].min(-1)
    return float((chroma >= min_chroma).mean())
