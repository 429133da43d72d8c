"""Device-side health checks of the simulation (no host sync per step)."""

from __future__ import annotations

import warp as wp


@wp.kernel
def accumulate_overflow(
    step_overflow: wp.array[wp.int32],  # (N,) solver overflow bits of the latest substep
    # outputs
    overflow_seen: wp.array[wp.int32],  # (N,) OR of all bits since the last clear
):
    """One thread per world: remember every capacity-overflow bit the solver raised."""
    w = wp.tid()
    overflow_seen[w] = overflow_seen[w] | step_overflow[w]
