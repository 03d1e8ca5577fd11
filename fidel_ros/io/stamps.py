"""The time of a message: its header stamp, or when it was received when the header has none.

A driver that leaves its header stamps at zero (or sets them negative) has not said when its
message was taken. The monitor and `fidel replay` then take the time it was received: live,
the node's clock when the subscription received it; from a recording, the bag's log time
(when the recorder received it). The bag reader and the node apply this one function, to
camera frames and joint states alike, so a recording made beside the node is replayed on
the times the node saw. Stamps that repeat or go backwards are used as they are, and counted
(fidel_ros.runtime.frames.EpisodeStamps).
"""

from __future__ import annotations

# Two streams whose stamps are this many seconds or more apart are likely stamped by two
# clocks (one driver on use_sim_time, the other not): the reasons that count their frames say
# so (joint states: fidel_ros.runtime.joints; cameras: fidel_ros.runtime.frame_sets).
CLOCKS_APART_S = 60.0


def message_time(header_ns: int, received_ns: int) -> tuple[int, bool]:
    """(the message's time in ns, whether its header stamp was unset: zero or negative)."""
    if header_ns > 0:
        return int(header_ns), False
    return int(received_ns), True
