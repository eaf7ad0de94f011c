"""Look at a replay's recording as a person does: serve it with Rerun's web viewer on 127.0.0.1, load it in headless
Chromium (Debian's `chromium`, software WebGL through SwiftShader) and save screenshots once the scene has drawn.

    .venv/bin/python scripts/view_check.py REPLAY.rrd [--out FOLDER] [--shots 2] [--every 10]

A developer's check, not CI's: run it on every change to the view (replay/view.py) and look at the pictures. The
viewer opens a recording at its first sample and plays, slowly in software; the first shot is taken as soon as the
scene shows an estimate's colour, the others `--every` seconds later. Exit 1, with one line, when Chromium is missing
or the scene never draws.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import io
import json
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import aiohttp
import numpy as np
from PIL import Image

from replay import view

WINDOW = (1600, 1000)
DRAWN_COLOURS = [view.ESTIMATE_COLOURS[name] for name in ("reference", "cascade")]
LOAD_TIMEOUT_S = 180.0


def chromium() -> str | None:
    """The Chromium executable on PATH, if any."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def scene_drawn(png: bytes) -> bool:
    """Whether the left half of the page (the scene views) shows the reference's or the cascade's colour."""
    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=int)
    left = pixels[:, : pixels.shape[1] // 2]
    return any(int(np.sum(np.all(np.abs(left - colour) <= 12, axis=-1))) > 200 for colour in DRAWN_COLOURS)


async def screenshots(browser: str, url: str, out: Path, shots: int, every_s: float) -> list[Path]:
    """`shots` PNGs of `url` in `out`: the first once the scene has drawn, then one every `every_s` seconds."""
    port = _free_port()
    with tempfile.TemporaryDirectory() as profile:
        process = subprocess.Popen(
            [
                browser,
                "--headless=new",
                "--no-sandbox",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                f"--window-size={WINDOW[0]},{WINDOW[1]}",
                f"--remote-debugging-port={port}",
                f"--user-data-dir={profile}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            async with aiohttp.ClientSession() as http:
                page = await _page(http, port)
                async with http.ws_connect(page, max_msg_size=0) as devtools:
                    return await _shoot(_Session(devtools), url, out, shots, every_s)
        finally:
            process.terminate()
            process.wait(timeout=10)


class _Session:
    """Calls over the Chrome DevTools protocol, one at a time."""

    def __init__(self, devtools: aiohttp.ClientWebSocketResponse) -> None:
        self.devtools, self.calls = devtools, 0

    async def call(self, method: str, **params: object) -> dict:
        self.calls += 1
        await self.devtools.send_json({"id": self.calls, "method": method, "params": params})
        while True:
            message = json.loads((await self.devtools.receive()).data)
            if message.get("id") == self.calls:
                return message.get("result", {})


async def _page(http: aiohttp.ClientSession, port: int) -> str:
    """The DevTools websocket of the browser's page, once it answers."""
    deadline = time.monotonic() + 30
    while True:
        try:
            async with http.get(f"http://127.0.0.1:{port}/json") as response:
                targets = await response.json()
            return next(t["webSocketDebuggerUrl"] for t in targets if t["type"] == "page")
        except (aiohttp.ClientError, StopIteration):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)


async def _shoot(session: _Session, url: str, out: Path, shots: int, every_s: float) -> list[Path]:
    await session.call("Page.navigate", url=url)
    deadline = time.monotonic() + LOAD_TIMEOUT_S
    while True:
        await asyncio.sleep(2)
        png = base64.b64decode((await session.call("Page.captureScreenshot", format="png"))["data"])
        if scene_drawn(png):
            break
        if time.monotonic() > deadline:
            (out / "never-drawn.png").write_bytes(png)
            raise TimeoutError(f"the scene did not draw within {LOAD_TIMEOUT_S:.0f} s: see {out / 'never-drawn.png'}")
    written = []
    for k in range(shots):
        if k:
            await asyncio.sleep(every_s)
            png = base64.b64decode((await session.call("Page.captureScreenshot", format="png"))["data"])
        path = out / f"view-{k + 1}.png"
        path.write_bytes(png)
        written.append(path)
    return written


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recording", type=Path)
    parser.add_argument("--out", type=Path, help="folder for the screenshots (default: view-check/ beside the recording)")
    parser.add_argument("--shots", type=int, default=2)
    parser.add_argument("--every", type=float, default=10.0, help="seconds between shots")
    args = parser.parse_args(argv)
    browser = chromium()
    if browser is None:
        print("chromium not found: apt-get install chromium", file=sys.stderr)
        return 1
    if not args.recording.is_file():
        print(f"{args.recording}: no such recording", file=sys.stderr)
        return 1
    out = args.out or args.recording.parent / "view-check"
    out.mkdir(parents=True, exist_ok=True)
    try:
        url = view.open_viewer(args.recording, spawn=False, serve=True)
        assert url is not None  # serve=True always gives one
        for path in asyncio.run(screenshots(browser, url, out, args.shots, args.every)):
            print(path)
    except (TimeoutError, RuntimeError) as e:
        print(e, file=sys.stderr)
        return 1
    finally:
        view.stop_serving()
    return 0


if __name__ == "__main__":
    sys.exit(main())
