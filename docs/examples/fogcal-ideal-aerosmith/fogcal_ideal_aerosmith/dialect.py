"""The facts of the dialect, in one place, for the driver and the simulator.

From public code that drove Ideal Aerosmith single-axis tables (AERO 800 / AERO 4000 controllers):
3-letter mnemonics, one command a line; an action command is answered by the response terminator
alone, a query (ending in ``?``) by its value. To verify against the controller's manual: the
terminator, the number format, the units (°/s, °/s², ° on the dial [0, 360)), and what the controller
answers to a command it refuses (here: a line that is not empty).
"""

from __future__ import annotations

ENCODING = "ascii"
# The line ending of a command and of a reply.
TERMINATOR = b"\r\n"

SERVO = "SRV"  # SRV 1: servo (motor) on; SRV 0: off
ACCELERATION = "ACL"  # ACL <°/s²>
JOG = "JOG"  # JOG <°/s>: turn at a rate (rate mode)
POSITION = "P"  # P<°>: go to an angle on the dial (position mode), the short way round
STOP = "STO"  # stop all motion, at the acceleration set with ACL
POSITION_QUERY = "PPO?"  # the angle on the dial, degrees in [0, 360)

# Digits of a number on the wire: the position query's 1e-6° is below any encoder's step.
DECIMALS = 6


def number(value: float) -> str:
    return f"{value:.{DECIMALS}f}"
