"""Which active-view sets to ask the assessment about speculatively, before Eq. 1's replacement has run.

The assessment question is about the active views Eq. 1's replacement keeps. It can only be asked once the
ranking round has answered, unless it is asked, in that same round, about sets the replacement is likely to
keep; the answer for the set it does keep is then the protocol's own answer (the same question about the same
images), and the others are spent. ``likely_sets`` orders the candidates:

1. the incumbent set (last step's active views, or the initial views) as it is;
2. the sets one swap away, the incumbent with one view ``o`` replaced in place by an unused view ``i`` (in place,
   because that is where ``equations.replace_views`` puts it, and the layout shows the views in that order), most
   likely first: by ``prior[i] - prior[o]``, the previous step's view ranks (``DecideRequest.view_prior``).

Why that order: with eager ranking the replacement ends with the top ``active_views`` views by this step's s_v, and
the incumbent is the top of the previous step's s_v. If a view's rank is its previous rank plus noise of one scale,
the chance that ``i`` now beats ``o`` is monotone in ``prior[i] - prior[o]``, so the swap most likely to happen is
of the incumbent ranked lowest against the unused view ranked highest, then the next-closest pairs. Pairs without
a prior for both views come after every pair with one, in a fixed order (the last incumbent position first, the
unused views by id), so the first step of an episode still speculates deterministically. Sets two or more swaps
away are not speculated: each is less likely than some one-swap set under that model and there are C(u, 2) C(a, 2)
of them.
"""

from __future__ import annotations

import math


def likely_sets(
    incumbent: list[int], views: list[int], prior: dict[int, float], count: int
) -> list[list[int]]:
    """Up to ``count`` active-view lists, the incumbent first, then one-swap lists most likely first."""
    if count < 1:
        raise ValueError(f"speculate_sets must be at least 1, got {count}")
    sets = [list(incumbent)]
    unused = [v for v in views if v not in incumbent]
    pairs: list[tuple[float, int, int]] = []
    for position, out in enumerate(incumbent):
        for into in unused:
            known = out in prior and into in prior
            gap = prior[into] - prior[out] if known else -math.inf
            # Sort key: known gaps first, largest first; then the later incumbent position, then the lower id.
            pairs.append((-gap, -position, into))
    pairs.sort()
    for _, negative_position, into in pairs[: count - 1]:
        swapped = list(incumbent)
        swapped[-negative_position] = into
        sets.append(swapped)
    return sets
