"""One tiny mvsa-splatfacto run, trained by ``ns-train`` itself, shared by the tests of nerfstudio's
own tools (tests/test_ns_tools.py, tests/test_viewer_browser.py): trained once per pytest process.

A 10-view 64x48 synthetic room with oracle maps, 30 iterations; nerfstudio's default split holds
one view out (so ns-eval has an image to evaluate). Mostly nerfstudio's start-up (~15-40 s on 2 cores).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path
from typing import Dict, List

VIEWS, WIDTH, HEIGHT, ITERATIONS = 10, 64, 48, 30
_RUNS: Dict[str, Path] = {}


def ns_command(name: str) -> str:
    """The venv's nerfstudio console script ``name`` (ns-train, ns-export, ...)."""
    path = Path(sys.executable).parent / name
    assert path.is_file(), f"{path} missing: install nerfstudio in the venv (make setup)"
    return str(path)


def tool_env(tmp: Path) -> Dict[str, str]:
    """The environment of a nerfstudio command as a user has it, with an empty torch hub cache
    (LPIPS cannot download its AlexNet weights: the offline case CI is in)."""
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", TORCH_HOME=str(tmp / "empty_torch_home"))
    env.pop("MVSA_DEBUG", None)
    return env


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def tiny_run(tmp_path_factory) -> Path:
    """config.yml of the shared run (trained on first use)."""
    if "config" in _RUNS:
        return _RUNS["config"]
    from mvsa_splat.captures.synthetic.synth import synthesize_capture
    from mvsa_splat.splat.datamanager import write_maps_from_ground_truth

    base = tmp_path_factory.mktemp("ns_tiny_run")
    capture = base / "room"
    synthesize_capture(capture, scene="room", views=VIEWS, width=WIDTH, height=HEIGHT, points=400, seed=3, colmap=False)
    write_maps_from_ground_truth(capture, relative_noise=0.03, normal_noise_deg=3.0, seed=11)
    command: List[str] = [
        ns_command("ns-train"), "mvsa-splatfacto", "--data", str(capture), "--max-num-iterations", str(ITERATIONS),
        "--vis", "tensorboard", "--machine.device-type", "cpu", "--output-dir", str(base / "outputs"),
        "--experiment-name", "tiny", "--timestamp", "run",
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, env=tool_env(base))
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    config = base / "outputs" / "tiny" / "mvsa-splatfacto" / "run" / "config.yml"
    assert config.is_file(), result.stdout[-2000:]
    _RUNS["config"] = config
    return config


def latest_checkpoint(config: Path) -> Path:
    checkpoints = sorted((config.parent / "nerfstudio_models").glob("step-*.ckpt"))
    assert checkpoints, f"no checkpoint beside {config}"
    return checkpoints[-1]
