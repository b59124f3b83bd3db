"""Checks `mvsa_splat precompute` makes before it writes anything: option ranges, the device, the
output folder (writable, room for the maps), and the one-writer lock of the maps folder."""

from __future__ import annotations

import contextlib
import math

import torch

from mvsa_splat.precompute import distributed as dist_utils
from mvsa_splat.precompute import maps_folder as pio

SIZE_MULTIPLE = 32


class PrecomputeInputError(ValueError):
    """Bad input to the precompute (the message says what and how to fix it)."""


def _error(message: str) -> Exception:
    return PrecomputeInputError(message)


# option -> (lowest, highest, lowest allowed itself); None = unbounded. Checked before anything runs.
OPTION_RANGES = {
    "num_sources": (1, None, True), "batch_size": (1, None, True), "cache_mb": (0, None, True),
    "loader_threads": (1, 64, True), "num_threads": (1, 1024, True), "preview_width": (16, 4096, True),
    "max_pixels": (SIZE_MULTIPLE * SIZE_MULTIPLE, None, True), "confidence_rel_depth": (0.0, 1.0, False),
    "confidence_reproj_px": (0.0, None, False), "sky_threshold": (0.0, 1.0, True),
    "normal_smoothing": (0.0, 100.0, True),
}


def check_option_ranges(config) -> None:
    """Every numeric option within its range, else PrecomputeInputError naming the flag and the range."""
    for name, (low, high, closed) in OPTION_RANGES.items():
        value = getattr(config, name)
        if value is None and name in ("num_threads", "max_pixels"):
            continue
        flag = "--" + name.replace("_", "-")
        span = f"{'[' if closed else '('}{low}, {'inf)' if high is None else f'{high}]'}"
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise _error(f"{flag} {value!r}: expected a number in {span}")
        if (value < low if closed else value <= low) or (high is not None and value > high):
            raise _error(f"{flag} {value}: must be in {span}")


def check_device(device: str) -> None:
    """--device names a device this machine has (before anything is loaded or written)."""
    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError):
        raise _error(f"--device {device!r}: expected cpu, cuda or cuda:N") from None
    if parsed.type == "cpu":
        return
    if parsed.type != "cuda":
        raise _error(f"--device {device!r}: only cpu and cuda[:N] are supported")
    if not torch.cuda.is_available():
        raise _error(f"--device {device}: no CUDA device is available on this machine "
                                   f"(torch.cuda.is_available() is False); use --device cpu")
    count = torch.cuda.device_count()
    if parsed.index is not None and parsed.index >= count:
        raise _error(f"--device {device}: this machine has {count} CUDA device(s), "
                                   f"cuda:0..cuda:{count - 1}")


def check_output_writable(maps: pio.MapsFolder, frames: list, rank) -> None:
    """The maps folder can be created and written, with room for the maps of ``frames``."""
    import shutil
    import tempfile

    from mvsa.atomic_io import describe_write_error

    if not rank.is_main:
        return
    root = maps.root
    try:
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=root, prefix=".write-check-", delete=True) as probe:
            probe.write(b"0")
            probe.flush()
        free = shutil.disk_usage(root).free
    except OSError as err:
        raise _error(f"--output: {describe_write_error(root, err)}") from None
    # depth float32 + normal float16 x 3 + confidence float32, per pixel; previews are small
    needed = sum(f.width * f.height * 14 for f in frames if not maps.has("confidence", f.image_path.stem))
    if needed > free:
        raise _error(f"--output {root}: the maps of {len(frames)} frames need about "
                                   f"{needed / 2**20:.0f} MiB but only {free / 2**20:.0f} MiB are free; free some "
                                   f"space or choose another --output")


@contextlib.contextmanager
def writer_lock(maps: pio.MapsFolder, rank):
    """One precompute per maps folder: rank 0 holds MapsFolder.writer_lock for every rank."""
    problem = None
    with contextlib.ExitStack() as stack:
        if rank.is_main:
            try:
                stack.enter_context(maps.writer_lock())
            except pio.MapsLockedError as err:
                problem = err
        if not dist_utils.all_ok(rank, problem is None):
            raise problem or pio.MapsLockedError(f"{maps.root}: rank 0 could not lock it; see its message")
        yield
