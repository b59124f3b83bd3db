"""``all`` / ``every:K``: the frame-stride selection shared by ``precompute --frames`` and ``mesh --views``.

Torch-free, so that both commands (and fusion, which takes the parsed stride) use the same rule.
"""

from __future__ import annotations


def parse_every(selection: str, flag: str, error: type[ValueError] = ValueError) -> int | None:
    """The stride K of ``every:K`` (``all`` is ``every:1``); None for any other kind of selection.

    A malformed ``every:`` (K not an integer >= 1) raises ``error`` with a message naming ``flag``,
    so each command reports it as its own bad input.
    """
    text = selection.strip().lower()
    if text == "all":
        return 1
    if not text.startswith("every:"):
        return None
    try:
        stride = int(text.split(":", 1)[1])
    except ValueError:
        stride = 0
    if stride < 1:
        raise error(f"{flag} {selection!r}: expected every:K with an integer K >= 1 (every K-th frame)")
    return stride
