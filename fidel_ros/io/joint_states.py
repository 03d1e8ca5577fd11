"""Joint states as recordings and the node hold them: one sample per message, by source.

A *source* is the set of joint names its messages give (one driver that publishes every
joint is one source; an arm's driver and a gripper's publishing apart are two). What a frame
waits for before its joint state is taken (``states_cover``) is shared by the bag reader
(fidel_ros.io.bags) and the node's pairing (fidel_ros.runtime.joints), so that both wait for
the same states, as is how long a silent driver's last state is kept (``HORIZON_S``).
"""

from __future__ import annotations

from collections.abc import Collection, Iterable

import numpy as np

# One joint state as received: stamp_ns, positions, the joint names the message gives.
JointSample = tuple[int, np.ndarray, tuple[str, ...]]

# States older than this behind the newest are forgotten (a driver silent that long is gone);
# a state stamped further back than this starts a new time base (a recording played again, a
# clock reset): the node drops the rest.
HORIZON_S = 2.0


def states_cover(sources: Iterable[tuple[str, ...]], after: Collection[tuple[str, ...]],
                 joints: Collection[str] | None = None) -> bool:
    """True when a frame has every state it waits for: of each source, a state at or after
    the frame (the sources in ``after``) or, for each of its joints (of ``joints`` only,
    when given: the memory's), another source's state at or after it naming that joint. A
    source that names no joints is covered by its own state only. A driver that sends the
    same joints more slowly than another is thus not waited for."""
    for names in sources:
        if names in after:
            continue
        if not names:
            return False
        wanted = [name for name in names if joints is None or name in joints]
        if not all(any(name in other for other in after) for name in wanted):
            return False
    return True
