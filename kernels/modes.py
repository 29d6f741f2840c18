"""What one launch of a task's step kernel does; the host passes one of these as ``mode`` (``saft_warp.envs.base.Mode``
is the same values as an enum)."""

import warp as wp

MODE_STEP = wp.constant(0)  # advance one step: reward, episode counters, reset the worlds whose time is up
MODE_RESET_ALL = wp.constant(1)  # reset every world, drawing from each world's current random stream
MODE_RESEED_ALL = wp.constant(2)  # reseed every world's random stream from the seed, then reset every world
MODE_STATE_SET = wp.constant(3)  # the state was written from outside: recompute what derives from it
