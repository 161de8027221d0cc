"""brakesense: live per-wheel brake force, road friction and vehicle mass estimation on the CAN bus.

Implements Nguyen Minh & Jung, "Integrated Estimation Strategy of Brake Force Cooperated with ANN
Based Road Condition Classifier and Vehicle Mass Identification Using Static Suspension
Deflections", Appl. Sci. 2022, 12(19), 9727.
"""

__version__ = "0.1.0"

from brakesense import _core_build

# compiled estimation modules only where they are their sources compiled (see there)
_core_build.install()
