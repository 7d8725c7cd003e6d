"""Candidate id -> colour: one mapping for every view, prompt, legend and dashboard.

Colours are chosen to stay distinct from each other and from the scene's greys and wood; names are what a prompt
says ("T3 is orange"). Ids beyond the palette wrap around (a step never has more than a handful of candidates).
"""

from __future__ import annotations

PALETTE: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("red", (230, 25, 75)),
    ("blue", (0, 90, 230)),
    ("green", (30, 180, 60)),
    ("orange", (245, 130, 48)),
    ("purple", (145, 30, 180)),
    ("cyan", (20, 200, 220)),
    ("magenta", (240, 50, 230)),
    ("yellow", (230, 200, 0)),
    ("brown", (140, 80, 20)),
    ("navy", (0, 0, 128)),
    ("lime", (160, 230, 30)),
    ("teal", (0, 128, 128)),
)


def colour_name(candidate_id: int) -> str:
    return PALETTE[(candidate_id - 1) % len(PALETTE)][0]


def colour_rgb(candidate_id: int) -> tuple[int, int, int]:
    return PALETTE[(candidate_id - 1) % len(PALETTE)][1]


def colour_bgr(candidate_id: int) -> tuple[int, int, int]:
    r, g, b = colour_rgb(candidate_id)
    return (b, g, r)


def label(candidate_id: int) -> str:
    return f"T{candidate_id}"
