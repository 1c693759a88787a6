"""Screenshots of each view of `ttviz view` for the README, and every panel change's time, through a real browser.

    .venv/bin/python scripts/app_screenshots.py --run recordings/local-s11 --out docs/screenshots

Starts the app in this process on the shipped library and evaluation tasks (with `--run`, its failed attempts),
drives it with Playwright and Debian Chromium at 1600 x 1000 as a user would, saves one PNG per view and prints
one JSON object: each panel change's `RedrawTiming` (from the callback to the end of the redraw that showed it;
preview and execution fits), the wall time of the changes that run the simulator (a rollout, a replay) and, with
`--run`, the time from loading the page to the first failed attempt's why line being visible.
"""

from __future__ import annotations

import argparse
import json
import socket
import time
from pathlib import Path

CHROMIUM_ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--disable-background-networking", "--no-first-run"]
VIEWPORT = {"width": 1600, "height": 1000}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(predicate, timeout: float, what: str) -> float:
    start = time.perf_counter()
    while time.perf_counter() - start < timeout:
        if predicate():
            return time.perf_counter() - start
        time.sleep(0.02)
    raise TimeoutError(f"timed out after {timeout} s waiting for {what}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, help="a run directory: shoot the failure browser too")
    parser.add_argument("--out", type=Path, default=Path("docs/screenshots"))
    parser.add_argument("--chromium", type=Path, default=Path("/usr/bin/chromium"))
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    from ttviz.app.app import App
    from ttviz.app.config import ViewConfig

    args.out.mkdir(parents=True, exist_ok=True)
    app = App(ViewConfig(run=args.run, port=_free_port())).start()
    st = app.state
    walls: dict[str, float] = {}
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(args.chromium), headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport=VIEWPORT)
            page.set_default_timeout(120_000)
            t0 = time.perf_counter()
            page.goto(app.url)

            def row(label: str):
                return page.locator("div.mantine-Flex-root", has=page.locator("label", has_text=label)).last

            def pick(label: str, option: str) -> None:
                row(label).get_by_role("combobox").click()
                page.get_by_role("option", name=option, exact=False).first.click()

            def shot(name: str, settle: float = 3.0) -> None:
                time.sleep(settle)  # the scene streams to the browser and SwiftShader renders it
                page.screenshot(path=args.out / f"{name}.png")

            def drawn(timeout: float = 120.0) -> None:
                version = st.version
                _wait(lambda: app.drawn_version >= version, timeout, "the execution fits drawn")

            row("Library entry").wait_for()
            if args.run is not None:  # a new user's first question: why did the first failed attempt fail?
                page.get_by_text("why:", exact=True).first.wait_for(state="visible")
                walls["page load → why line visible"] = time.perf_counter() - t0
            drawn()
            shot("registration")
            entries = app.library.originals()
            pick("Library entry", entries[1].id)
            drawn()
            for method in ("Known correspondences", "Rope-aware", "TPS-RPM"):
                pick("Warp method", method)
                drawn()
            row("Side by side").locator("input[type=checkbox]").check()
            drawn(300)
            shot("fig4", settle=20.0)  # software WebGL rasterizes the captions' glyphs a few per frame
            pick("Camera", "side")
            drawn()
            shot("fig4_side", settle=8.0)
            pick("Camera", "top")
            row("Side by side").locator("input[type=checkbox]").uncheck()
            drawn()
            box = row("Task index").locator("input").last
            box.fill("1")
            box.press("Enter")
            _wait(lambda: st.selection.scene_key[1] == 1, 30, "task 1 selected")
            drawn(300)
            page.get_by_role("button", name="Execute transfer").click()
            walls["execute → rollout drawn"] = _wait(
                lambda: st.rollout is not None and app.rollout_view.drawn[0] == st.rollout_version, 300, "the rollout"
            )
            shot("rollout")
            if args.run is not None:
                pick("Cause", "sim_fault")
                _wait(lambda: st.selection.attempt is not None, 30, "an attempt")
                t0 = time.perf_counter()
                page.get_by_role("button", name="Show step registration").click()
                _wait(lambda: app._drawn_signature[:1] == ("step",), 300, "the failure step")
                walls["show step (replay + fit) → drawn"] = time.perf_counter() - t0
                shot("failure_step")
                last = len(st.jobs.replays.values()[0].record.steps) - 1
                box = row("Step").locator("input").last
                box.fill(str(last))
                box.press("Enter")
                _wait(lambda: st.selection.step == last, 30, "the last step selected")
                _wait(lambda: app._drawn_signature[:2] == ("step", st.version), 300, "the last step drawn")
                pick("Warp shown", "runner-up")
                _wait(lambda: st.selection.shown is not None, 30, "a runner-up")
                _wait(lambda: app._drawn_signature[:2] == ("step", st.version), 300, "the runner-up drawn")
                shot("failure_runner_up")
                t0 = time.perf_counter()
                page.get_by_role("button", name="Replay attempt").click()
                _wait(lambda: st.rollout is not None and app.rollout_view.drawn[0] == st.rollout_version, 300,
                      "the replay")  # fmt: skip
                walls["replay (cached) → rollout drawn"] = time.perf_counter() - t0
                n = len(st.rollout.times) - 1
                box = row("Frame").locator("input").last
                box.fill(str(n))
                box.press("Enter")
                _wait(lambda: app.gui.diagram.visible, 60, "the verdict")
                shot("replay")
            browser.close()
    finally:
        app.stop()
    timings = [
        {"what": t.what, "quality": t.quality, "total_ms": round(t.total_ms), "compute_ms": round(t.compute_ms)}
        for t in st.timings
    ]
    print(json.dumps({"timings": timings, "wall_s": {k: round(v, 2) for k, v in walls.items()}}, indent=1))


if __name__ == "__main__":
    main()
