"""Every bound a peer holds the network to, in one place (docs/design.md "Structural checks").

The codec checks the wire ranges at decode (a message outside them is dropped,
counted and logged like any malformed one); the coordinator, the proxy and the
session read the table and queue sizes from here.  A number that is not here
is not a network bound.
"""

from __future__ import annotations

__all__ = [
    "MAX_MESSAGE_BYTES",
    "KEPT_MAX_BYTES",
    "MAX_TRANSPORT_MESSAGE_BYTES",
    "MAX_SEQUENCE",
    "MAX_STRING",
    "MAX_NAME",
    "MAX_INT_BITS",
    "MAX_EPOCH",
    "MAX_FLOAT",
    "FIELD_RANGES",
    "MAX_SUBTASKS",
    "MAX_ACTIVE_MISSIONS",
    "MAX_ACTIVE_SUBTASKS",
    "MAX_RECORDS",
    "MAX_UNKNOWN_MISSIONS",
    "UNKNOWN_CATCHUP_S",
    "UNKNOWN_RATE_HZ",
    "MAX_INBOX",
    "MAX_INBOX_BYTES",
    "MAX_STATUS_HELD",
    "MAX_WAIT_S",
    "MAX_PUBLISHERS",
    "MAX_SILENT_DOUBLINGS",
    "SILENT_FORGET_BOUNDS",
]

# --- one message
MAX_MESSAGE_BYTES = 1 << 20  # 1 MiB: the codec refuses a larger sample
KEPT_MAX_BYTES = 64 * 1024  # the largest message a process keeps decoded (guard's recent envelopes, the codec's memo)
# what Zenoh itself reassembles (key expression and headers on top of the codec's limit);
# Zenoh's own default is 1 GiB, so a single 200 MB put was buffered whole before any check
MAX_TRANSPORT_MESSAGE_BYTES = MAX_MESSAGE_BYTES + (64 << 10)
MAX_SEQUENCE = 4096  # items in any array or map of a body
MAX_STRING = 1 << 16  # characters in any free-text string
MAX_NAME = 64  # characters in a name that goes into keys (swarm, robot, mission, sub-task, writer)
MAX_INT_BITS = 63  # every wire int fits in a signed 64-bit int with room to add one
MAX_EPOCH = 1 << 53  # a claim's epoch; past it no hand-over could follow
MAX_FLOAT = 1e15  # |x| of any wire float without a range of its own (mission clocks reach ~1e11)

# Ranges of numeric fields, checked at decode: "<Record>.<field>": (lowest, highest), both
# included.  Mission-file values pass them with room to spare (kb/loader.py refuses less).
FIELD_RANGES: dict[str, tuple[float, float]] = {
    "Envelope.seq": (0, (1 << MAX_INT_BITS) - 1),
    "Envelope.boot": (0, (1 << MAX_INT_BITS) - 1),
    "Envelope.rate": (1e-6, 1e4),  # Hz
    "Gains.u1": (0.0, 1e3),
    "Gains.u2": (1e-9, 1e3),
    "Gains.K": (1, 10_000),
    "Gains.t_out": (1e-3, 600.0),  # mission seconds; a get waits at most MAX_WAIT_S wall seconds anyway
    "Mission.budget_s": (1e-3, 1e8),
    "SubTask.duration_s": (1e-3, 1e8),
    "SubTask.rate_act_ma": (0.0, 1e6),
    "SubTask.rate_servo_ma": (0.0, 1e6),
    "SubTask.rate_sens_ma": (0.0, 1e6),
    "SubTask.location": (-1e6, 1e6),  # metres
    "SubTask.robots": (1, 256),
    "SubTask.announced_at": (0.0, 1e12),
    "MissionSpec.speed": (1e-3, 1e4),
    "Status.speed": (1e-3, 1e4),
    "Status.battery_mah": (0.0, 1e9),
    "Status.slip": (0.0, 1e3),
    "Status.dropped": (0, (1 << MAX_INT_BITS) - 1),
    "Claim.epoch": (0, MAX_EPOCH),  # the coordinator refuses 0 (an epoch starts at 1)
    "Claim.utility": (0.0, 1e9),
    "HeldClaim.epoch": (0, MAX_EPOCH),
    "Command.epoch": (0, MAX_EPOCH),
    "Round.epoch": (0, MAX_EPOCH),
    "Round.latency_ms": (0.0, 1e9),
    "Bid.utility": (0.0, 1e9),
    "Bid.fitness": (0.0, 1e9),
    "Bid.done_epoch": (0, MAX_EPOCH),
    "Bid.held_epoch": (0, MAX_EPOCH),
    "UtilityValue.utility": (0.0, 1e9),
    "UtilityValue.fitness": (0.0, 1e9),
    "HandOver.epoch": (0, MAX_EPOCH),
    "SubtaskProgress.fraction": (0.0, 1.0),
    "Devices.scan": (0, (1 << MAX_INT_BITS) - 1),
    "DeviceReport.pin": (-1, 1 << 16),
    "DeviceReport.current_ma": (0.0, 1e6),
    "Scan.zeros": (0, (1 << MAX_INT_BITS) - 1),
    "RangeReading.range_m": (0.0, 1e6),
    "RangeReading.max_range_m": (0.0, 1e6),
    "RangeReading.sigma_m": (0.0, 1e6),
    "Record.speed": (1e-3, 1e4),
}

# --- what a peer keeps from the network
MAX_SUBTASKS = 256  # sub-tasks in one mission spec
MAX_ACTIVE_MISSIONS = 64  # missions running at once on one robot; a spec past it is refused
# sub-tasks of all missions running at once on one robot: its utility message lists each, so a spec
# past it is refused (else that message no longer encodes, and the robot logs it at every tick)
MAX_ACTIVE_SUBTASKS = MAX_SEQUENCE
MAX_RECORDS = 64  # finished missions kept for queries (oldest forgotten first)
MAX_UNKNOWN_MISSIONS = 16  # missions with claims but no spec yet (oldest evicted first)
UNKNOWN_CATCHUP_S = 5.0  # at most one catch-up per this many seconds for claims of unknown missions
UNKNOWN_RATE_HZ = 50.0  # claims and rounds of unknown missions decoded per second; the rest dropped undecoded
MAX_INBOX = 10_000  # messages waiting for a proxy's loop; past it new ones are dropped
MAX_INBOX_BYTES = 16 << 20  # and their payloads' bytes: a flood of near-limit claims must not grow a peer
MAX_STATUS_HELD = 256  # held claims listed in one status (the rest counted, not listed)
MAX_WAIT_S = 30.0  # wall seconds any get may wait, whatever t_out a mission spec names
# a first join's re-read asks the robots that came one by one (their relays, one get after another)
# up to this many; more at once (a starting robot's many tokens, two groups that never met) ask
# everyone in one get
MAX_ASKED_ALONE = 16
# a robot counted silent and heard again doubles its silence bound (at most this many times in a
# row), until it was heard without such a false silence for this many plain bounds
MAX_SILENT_DOUBLINGS = 3
SILENT_FORGET_BOUNDS = 16
# a sub-task held by the same first holder, its turn (its predecessors done, none of its other work
# before it), for more than this many times its duration_s without a finish, is re-auctioned without that holder, who becomes a suspect (docs/threat-model.md "Hog")
OVERRUN_FACTOR = 4.0
MAX_PUBLISHERS = 512  # publishers kept declared per session (least recently used undeclared first)
