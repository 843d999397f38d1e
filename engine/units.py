"""The length unit a run's outputs state: metres, or the arbitrary scale of a monocular run.

A monocular run without `mono.known_scale_m` (the first baseline in metres) has no metric cue:
its lengths are in units of about the first keyframe baseline (|t| = 1 at initialisation; the
windowed BA and loops can drift it). Every output then says so instead of claiming metres.
"""

from __future__ import annotations

METRES = "m"
ARBITRARY = "arbitrary"
ARBITRARY_NOTE = (
    "arbitrary scale: monocular run without mono.known_scale_m, lengths in units of about "
    "the first keyframe baseline, not metres"
)


def unit_comment(unit: str) -> str:
    """The header comment (PLY, OBJ) that states a length unit.

    Args:
        unit: METRES or ARBITRARY.

    Returns:
        "unit metres", or "unit arbitrary (...)" with ARBITRARY_NOTE.
    """
    return "unit metres" if unit == METRES else f"unit {ARBITRARY} ({ARBITRARY_NOTE})"


def unit_words(unit: str, note: bool = False) -> str:
    """The unit in running text (TUM headers, messages).

    Args:
        unit: METRES or ARBITRARY.
        note: for ARBITRARY, the whole ARBITRARY_NOTE instead of the short words.

    Returns:
        "metres", "arbitrary units (not metres)" or ARBITRARY_NOTE.
    """
    if unit == METRES:
        return "metres"
    return ARBITRARY_NOTE if note else "arbitrary units (not metres)"
