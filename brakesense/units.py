"""Units and constants shared by every layer (SI inside: these are the conversions at the edges)."""

from typing import Final

WHEELS: Final = ("FL", "FR", "RL", "RR")  # the wheel order everywhere
G: Final = 9.80665  # standard gravity [m/s^2]
BAR: Final = 1.0e5  # [Pa]
KPH: Final = 1.0 / 3.6  # [m/s]
