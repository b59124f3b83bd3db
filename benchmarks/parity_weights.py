"""The parity recipe's synthetic weights (``../shared/parity/fill_weights.py``) as a checkpoint.

The benchmarks load it with ``mvsa.load_model``, as a user loads a real checkpoint (memory-mapped,
one copy of the weights), so that their timings and peak RSS are the user's.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

SHARED_PARITY = Path(__file__).resolve().parents[1].parent / "shared" / "parity"


def parity_checkpoint(kind: str, directory: Path) -> Path | None:
    """``directory/<kind>_parity_<recipe>.ckpt``, written once (reused when present); None when
    ``../shared/parity`` is missing."""
    fill_path = SHARED_PARITY / "fill_weights.py"
    if not fill_path.is_file():
        return None
    spec = importlib.util.spec_from_file_location("mvsa_parity_fill_weights", fill_path)
    fill = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fill)
    target = Path(directory) / f"{kind}_parity_{fill.RECIPE_VERSION}.ckpt"
    if target.is_file():
        return target

    import torch

    import mvsa
    from mvsa.checkpoint import save_model

    model = mvsa.build_model(kind, init="empty")
    own = model.state_dict()
    state = fill.fill_state_dict(fill.read_manifest(SHARED_PARITY / f"{kind}_state_dict.tsv"))
    model.load_state_dict({k: v for k, v in state.items() if k in own}, strict=False, assign=True)
    with torch.no_grad():
        return save_model(model, target)
