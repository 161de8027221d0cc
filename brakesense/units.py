"""Units and constants shared by every layer (SI inside: these are the conversions at the edges)."""

WHEELS = ("FL", "FR", "RL", "RR")  # the wheel order everywhere
G = 9.80665  # standard gravity [m/s^2]
BAR = 1.0e5  # [Pa]
KPH = 1.0 / 3.6  # [m/s]
