"""Helpers of the capture tests: rig variants of calib/rigs/small.toml, a capture runner, Ctrl-C."""

from __future__ import annotations

import re
from contextlib import contextmanager
from pathlib import Path

from nlospipe.progress import QUIET

ROOT = Path(__file__).resolve().parents[2]
SMALL = ROOT / "calib" / "rigs" / "small.toml"
CORRELATION = ROOT / "calib" / "correlation" / "pmd_correlation_ubc.npz"


def _toml(value) -> str:
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def write_rig(folder: Path, name: str, **values) -> Path:
    """small.toml with some keys replaced (each key must occur once), written to ``folder/name.toml``."""
    text = SMALL.read_text().replace('"../correlation/pmd_correlation_ubc.npz"', f'"{CORRELATION}"')
    for key, value in values.items():
        pattern = re.compile(rf"^{key} = .*$", re.M)
        assert len(pattern.findall(text)) == 1, key
        text = pattern.sub(f"{key} = {_toml(value)}", text)
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


def run(rig, out, frames=3, faults=(), resume=False, progress=QUIET, overwrite=False, scene="letters", **settings):
    """A ``--device sim`` capture through the stage API."""
    from nlospipe.stages.capture import CaptureSettings, run_capture, sim_devices

    calibration = settings.get("calibration", False)
    s = CaptureSettings(frames=frames, device="sim", scene=None if calibration else scene, seed=0, ambient=True,
                        samples_per_voxel=None if calibration else 4, **settings)
    devices, rendered = sim_devices(rig, s, faults=faults)
    bench = devices.bench
    result = run_capture(rig, s, out, devices, resume=resume, overwrite=overwrite, progress=progress,
                         rendered=rendered)
    return result, bench


class InterruptAt:
    """A progress sink that raises KeyboardInterrupt (as Ctrl-C would) at its n-th advance."""

    def __init__(self, n: int):
        self.n, self.calls = n, 0

    @contextmanager
    def task(self, description, total=None):
        def advance(amount=1, status=None):
            self.calls += 1
            if self.calls == self.n:
                raise KeyboardInterrupt

        yield advance

    def note(self, message):
        pass
