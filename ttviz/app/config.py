"""Command-line configs of `ttviz view` and `ttviz figure fig4` (light: no viser, mujoco or matplotlib here)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal


@dataclass(frozen=True)
class ViewConfig:
    """Open the inspection app (registrations, warped grids, rollouts, failed transfers) in a browser.

    Binds 127.0.0.1 by default; prints the URL (the next free port is used when `port` is busy). Reads only the
    files named here and files inside `run`.
    """

    library: Path | None = None
    """library directory (default: the shipped demos/default)"""
    tasks: Path | None = None
    """task-set file (default: the shipped tasks/eval.*)"""
    run: Path | None = None
    """experiment run directory: lists its failed attempts for replay"""
    cloud: Path | None = None
    """a scanned rope cloud (.ply .pcd .npy .npz .xyz .txt) shown as the test scene; more can be uploaded"""
    units: Literal["m", "mm"] = "m"
    """units of --cloud's coordinates"""
    host: str = "127.0.0.1"
    """interface to bind (0.0.0.0 exposes the app to the network)"""
    port: int = 8080
    """port to try first"""


@dataclass(frozen=True)
class FigureFig4Config:
    """Render the paper's Fig. 4 offline: one test state warped four ways (demo, TPS-RPM, known, bootstrapped)."""

    out: Path
    """PNG file to write"""
    library: Path | None = None
    """library directory (default: the shipped demos/default)"""
    tasks: Path | None = None
    """task-set file (default: the shipped tasks/eval.*)"""
    index: int = 0
    """task index of the test state"""
    run_seed: int = 0
    """observe the test state as evaluation attempt INDEX of a run with this seed does"""
    entry: str | None = None
    """library entry to warp from (default: the original entry cheapest to register to the test state)"""
    preview: bool = False
    """fit with the 10-iteration selection schedule instead of the 50-iteration execution one (a quick draft)"""
