"""The simulated rig: a deformable cup, water, a magnetic skin, a camera, gripper, arm and pump.

``SimRig`` implements :class:`rigs.rig.Rig`; ``SimConfig`` is its TOML-backed config. The
physics, every parameter and its source are in ``docs/simulation.md``.
"""

from rigs.sim.config import SimConfig
from rigs.sim.rig import SIM_EPOCH_NS, SimRig, sub_seeds

__all__ = ["SIM_EPOCH_NS", "SimConfig", "SimRig", "sub_seeds"]
